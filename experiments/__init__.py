"""Entry points: `run` (train), `bench` (throughput), `compare`, and their helpers.

Nothing is imported here: `run` parses its flags before it loads jax or an env, so that a
mistyped flag is answered at once.
"""
