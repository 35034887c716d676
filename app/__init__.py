"""The application layer: composes `policy` (torch) and `scenes` (MuJoCo).

The command line (`diffcontrol`), the viser web demo, rollouts, evaluation and benchmarks live
here. Nothing in `policy/` or `scenes/` imports from this package.
"""
