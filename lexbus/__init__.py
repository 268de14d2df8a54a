"""lexbus: the console entry point of the project (see ``lexbus --help``)."""
