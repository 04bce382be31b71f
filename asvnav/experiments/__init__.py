"""The paper's experiments (section V): `asvnav experiment`, its figures and docs/results.md.

- `protocol`: which methods run, the evaluation of every method on the two 500-scenario
  sets, the choice of the Fig. 6 episode and the Fig. 5 decision instants, results.json.
- `figures`: Fig. 3 (learning curves), Fig. 4 (success, time, energy), Fig. 5 (return
  distributions), Fig. 6 (trajectories), each drawn from the results dict alone.
- `report`: docs/results.md from results.json, with the Targets checks.
"""
