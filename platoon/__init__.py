"""NoisyNet-MADQN for multi-vehicle platoon overtaking: a teaching implementation.

Modules, in learning order: noisy (step 1), rewards (step 2), env (step 3), replay (step 4), madqn (step 5).
Benchmarks live apart, in bench. Importing one step imports only the earlier steps it builds on: the Gymnasium id
``platoon-overtaking-v0`` is registered by ``import platoon.env``.
"""
__version__ = "0.1.0"
