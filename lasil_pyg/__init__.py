"""lasil-pyg: learner-aware supervised imitation learning for long-term traffic simulation.

Subpackages (see docs/architecture.md for the data flow):

- ``lasil_pyg.data``: raw pNEUMA format, the prepared per-period cache, preparation.
- ``lasil_pyg.roads``: SUMO road networks, map matching, traffic-light schedules.
- ``lasil_pyg.synth``: SUMO-based synthetic pNEUMA generator.
- ``lasil_pyg.scene``: traffic scenes as PyG graphs.
- ``lasil_pyg.models``: EGATConv, the VAEs, the Gaussian policy, the LightningModule.
- ``lasil_pyg.datamodules`` / ``lasil_pyg.callbacks``: Lightning data and callbacks.
- ``lasil_pyg.sim``: the closed-loop simulator.
- ``lasil_pyg.metrics``, ``lasil_pyg.baselines``: evaluation and the SUMO baseline.
"""

__version__ = "0.1.0"
