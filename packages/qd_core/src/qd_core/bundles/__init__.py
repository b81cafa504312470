"""Shaped seed sets that ship with qd_core, read as `builtin:<name>` (README.md here says how
each was made); found by qmix_rl through the `playstyle_qd.bundles` entry-point group."""
