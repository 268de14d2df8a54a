"""``-conf lexbus.training.zoo.td3``: rl-zoo3 reads :data:`hyperparams`, the entries of
``training/zoo/td3.yml`` (:func:`lexbus.training.zoo.hyperparams_getattr`)."""

from lexbus.training.zoo import hyperparams_getattr

__getattr__ = hyperparams_getattr(__name__)
