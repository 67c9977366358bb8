"""NoisyNet-MADQN for multi-vehicle platoon overtaking: a teaching implementation.

Modules, in learning order: noisy (step 1), rewards (step 2), env (step 3), replay (step 4),
madqn (step 5), compare (step 6).
"""
__version__ = "0.1.0"

from platoon.env import register as _register

_register()
