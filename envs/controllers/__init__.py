"""The model-based controllers: what the learned policies build on and are measured against.

governor.py          the ring governor: a tension per motor from the symmetric mode's coast limit,
                     the friction estimated on line (the base of the ring's residual policies)
tracking.py          the section's tracking law: the paper's parabolic profile by computed torque
                     (the base of a case's [tracking] residual, and a baseline)
section_baselines.py the section's classical baselines for truss-eval --mismatch: open loop
                     (and its optimum), tracking told the friction or not, an exported policy
ring_search.py       CMA-ES over open-loop motor-tension profiles of a ring design (truss-search)
symmetric_limit.py   the shortest gentle deployment a pull-only ring allows (truss-limit)

The physics they use is in kernels/ (the symmetric mode: kernels/ring/symmetric.py).
"""
