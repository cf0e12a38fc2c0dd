"""``lasil-pyg synth``: SUMO-based synthetic pNEUMA generator (see :mod:`.generator`)."""

from lasil_pyg.synth.generator import SynthConfig, generate, run_synth

__all__ = ["SynthConfig", "generate", "run_synth"]
