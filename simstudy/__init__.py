"""The paper's simulation study: Algorithm 1 run on the simulator with unassisted baselines,
the reproduction of its figures and `tahsc sim check` (docs/simulation.md).

It sits above controller/ (the paper's controller) and rig/ (the simulator), beside protocol/."""
