"""A synthetic RGB-D registration benchmark with ambiguous geometry and unambiguous texture
(``coff make-synthetic``), written in the threedmatch layout so that the dataset plugin, the
pixel / patch stages and the evaluation run on it unchanged. See ``generate`` for the pipeline and
``ambiguity`` for the check that geometry alone fails where colour succeeds."""

from coff.data.synthetic.generate import PRESETS, GenerationReport, SyntheticConfig, build_scene, generate

__all__ = ["PRESETS", "GenerationReport", "SyntheticConfig", "build_scene", "generate"]
