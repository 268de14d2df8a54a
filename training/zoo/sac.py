"""``-conf lexbus.training.zoo.sac``: rl-zoo3 reads :data:`hyperparams`, the entries of
``training/zoo/sac.yml`` (:func:`lexbus.training.zoo.hyperparams_getattr`)."""

from lexbus.training.zoo import hyperparams_getattr

__getattr__ = hyperparams_getattr(__name__)
