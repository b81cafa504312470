"""qd_core: MAP-Elites over SMAX QMIX teams (QDax), with a QMIX policy-gradient emitter and
Iso+LineDD, seeded with pretrained policies, over the thesis' 10x10 grid.

Public entry points: `run_evolution` (qd_core.run), `load_repertoire` / `export_elite`
(qd_core.repertoire), `EvolveConfig` and `EmitterConfig` (qd_core.config)."""

__version__ = "0.1.0"
