"""``-conf lexbus.training.zoo.ppo``: rl-zoo3 reads :data:`hyperparams`, the entries of
``training/zoo/ppo.yml`` (:func:`lexbus.training.zoo.hyperparams_getattr`)."""

from lexbus.training.zoo import hyperparams_getattr

__getattr__ = hyperparams_getattr(__name__)
