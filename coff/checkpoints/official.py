"""Official checkpoints <-> this project's modules, through one explicit key map (SPEC 15).

Each rule pairs an official key template with ours; ``{name}`` placeholders match one dotted
segment (or the alternatives listed in ``_SEGMENTS``). The same table converts in both directions,
so export is the exact inverse of import.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import torch

from coff.utils.unpickling import load_failure_detail, weights_only_refusal

_SEGMENTS = {
    "block": r"encoder\d+_\d+|decoder\d+",
    "unary": r"unary1|unary2",
    "param": r"weight|bias",
    "layer": r"\d+",
    "qkvp": r"proj_q|proj_k|proj_v|proj_p",
    "proj": r"in_proj|out_proj",
    "embed": r"proj_d|proj_a",
    "part": r"encoder|decoder",
    "cnn": r"conv\d+|deconv\d+|bn\d+",
    "tensor": r"weight|bias|running_mean|running_var|num_batches_tracked",
}

# (official, ours) with {bb} = the official backbone prefix ('backbone' for GeoTransformer).
_BACKBONE_RULES = (
    ("{bb}.{block}.KPConv.weights", "backbone.{block}.conv.weight"),
    ("{bb}.{block}.KPConv.bias", "backbone.{block}.conv.bias"),
    ("{bb}.{block}.KPConv.kernel_points", "backbone.{block}.conv.kernel_points"),
    ("{bb}.{block}.norm.norm.{param}", "backbone.{block}.norm.{param}"),
    ("{bb}.{block}.norm_conv.norm.{param}", "backbone.{block}.conv_norm.{param}"),
    ("{bb}.{block}.{unary}.mlp.{param}", "backbone.{block}.{unary}.linear.{param}"),
    ("{bb}.{block}.{unary}.norm.norm.{param}", "backbone.{block}.{unary}.norm.{param}"),
    ("{bb}.{block}.unary_shortcut.mlp.{param}", "backbone.{block}.shortcut.linear.{param}"),
    ("{bb}.{block}.unary_shortcut.norm.norm.{param}", "backbone.{block}.shortcut.norm.{param}"),
    ("{bb}.{block}.mlp.{param}", "backbone.{block}.linear.{param}"),
)
_MATCHER_RULES = (
    ("transformer.embedding.embedding.div_term", "matcher.transformer.embedding.embedding.div_term"),
    ("transformer.embedding.{embed}.{param}", "matcher.transformer.embedding.{embed}.{param}"),
    ("transformer.{proj}.{param}", "matcher.transformer.{proj}.{param}"),
    ("transformer.transformer.layers.{layer}.attention.attention.{qkvp}.{param}",
     "matcher.transformer.layers.{layer}.attention.{qkvp}.{param}"),
    ("transformer.transformer.layers.{layer}.attention.linear.{param}", "matcher.transformer.layers.{layer}.attention_proj.{param}"),
    ("transformer.transformer.layers.{layer}.attention.norm.{param}", "matcher.transformer.layers.{layer}.attention_norm.{param}"),
    ("transformer.transformer.layers.{layer}.output.expand.{param}", "matcher.transformer.layers.{layer}.ffn_expand.{param}"),
    ("transformer.transformer.layers.{layer}.output.squeeze.{param}", "matcher.transformer.layers.{layer}.ffn_squeeze.{param}"),
    ("transformer.transformer.layers.{layer}.output.norm.{param}", "matcher.transformer.layers.{layer}.ffn_norm.{param}"),
    ("optimal_transport.alpha", "matcher.sinkhorn.dustbin_score"),
)
_COFF_RULES = (
    ("patchnet.{part}.{cnn}.{tensor}", "patch_encoder.{part}.{cnn}.{tensor}"),
    ("mlp.0.{param}", "fusion.linear.{param}"),
)


class CheckpointError(ValueError):
    """A checkpoint that cannot be read, or does not fit the model; the message lists what differs."""


@dataclass
class KeyMap:
    """An ordered list of (official template, ours template) rules."""

    rules: tuple[tuple[str, str], ...]
    _compiled: list = field(init=False, repr=False)

    def __post_init__(self):
        self._compiled = [(_compile(a), b, _compile(b), a) for a, b in self.rules]

    def to_ours(self, key: str) -> str | None:
        for official, ours, _, _ in self._compiled:
            if m := official.fullmatch(key):
                return ours.format(**m.groupdict())
        return None

    def to_official(self, key: str) -> str | None:
        for _, _, ours, official in self._compiled:
            if m := ours.fullmatch(key):
                return official.format(**m.groupdict())
        return None


def _compile(template: str) -> re.Pattern:
    pattern = re.escape(template)
    for name, alternatives in _SEGMENTS.items():
        pattern = pattern.replace(re.escape("{" + name + "}"), f"(?P<{name}>{alternatives})")
    return re.compile(pattern)


def geotransformer_key_map() -> KeyMap:
    rules = tuple((a.replace("{bb}", "backbone"), b) for a, b in _BACKBONE_RULES) + _MATCHER_RULES
    return KeyMap(rules)


def coff_key_map() -> KeyMap:
    """CoFF (SPEC 15): the backbone under ``kpconv.``, plus PatchNet (``patchnet.``) and the fusion MLP (``mlp.0``)."""
    rules = tuple((a.replace("{bb}", "kpconv"), b) for a, b in _BACKBONE_RULES) + _MATCHER_RULES + _COFF_RULES
    return KeyMap(rules)


def predator_key_map(model: torch.nn.Module) -> KeyMap:
    """Official OverlapPredator (``KPFCNN``, keys as in the fixture's keys.json) -> our ``backbone.*``.
    The official blocks are numbered (``encoder_blocks.i``, ``decoder_blocks.j``, upsampling blocks
    included), so the rules are spelt out per block of this model's architecture."""
    backbone = model.backbone
    rules: list[tuple[str, str]] = []
    blocks = [name for stage in backbone.encoder_names for name in stage]
    for i, name in enumerate(blocks):
        rules += [
            (f"encoder_blocks.{i}.KPConv.weights", f"backbone.{name}.conv.weight"),
            (f"encoder_blocks.{i}.KPConv.kernel_points", f"backbone.{name}.conv.kernel_points"),
            (f"encoder_blocks.{i}.{{unary}}.mlp.weight", f"backbone.{name}.{{unary}}.linear.weight"),
            (f"encoder_blocks.{i}.unary_shortcut.mlp.weight", f"backbone.{name}.shortcut.linear.weight"),
        ]
    for j, name in enumerate(backbone.decoder_names):  # each unary follows its upsampling block
        rules.append((f"decoder_blocks.{2 * j + 1}.mlp.weight", f"backbone.{name}.linear.weight"))
    rules += [
        ("epsilon", "backbone.log_temperature"),
        ("bottle.{param}", "backbone.bottleneck.{param}"),
        ("proj_gnn.{param}", "backbone.node_projection.{param}"),
        ("proj_score.{param}", "backbone.node_overlap.{param}"),
        ("gnn.layers.{layer}.conv1.weight", "backbone.gnn.layers.{layer}.edge1.weight"),
        ("gnn.layers.{layer}.conv2.weight", "backbone.gnn.layers.{layer}.edge2.weight"),
        ("gnn.layers.{layer}.conv3.weight", "backbone.gnn.layers.{layer}.merge.weight"),
        ("gnn.layers.{layer}.attn.proj.0.{param}", "backbone.gnn.layers.{layer}.query.{param}"),
        ("gnn.layers.{layer}.attn.proj.1.{param}", "backbone.gnn.layers.{layer}.key.{param}"),
        ("gnn.layers.{layer}.attn.proj.2.{param}", "backbone.gnn.layers.{layer}.value.{param}"),
        ("gnn.layers.{layer}.attn.merge.{param}", "backbone.gnn.layers.{layer}.message.{param}"),
        ("gnn.layers.{layer}.mlp.0.{param}", "backbone.gnn.layers.{layer}.mlp_expand.{param}"),
        ("gnn.layers.{layer}.mlp.3.{param}", "backbone.gnn.layers.{layer}.mlp_squeeze.{param}"),
    ]
    return KeyMap(tuple(rules))


#: layout name -> key map of a model of that layout
LAYOUTS = {"geotransformer": lambda model: geotransformer_key_map(), "coff": lambda model: coff_key_map(),
           "predator": predator_key_map}
# what each official layout's state dict is recognised by, for the hint of a mismatch
_LAYOUT_SIGNS = {"geotransformer": ("backbone.",), "coff": ("kpconv.", "patchnet."),
                 "predator": ("encoder_blocks.", "decoder_blocks.")}
_LAYOUT_NAMES = {"geotransformer": "GeoTransformer", "coff": "CoFF", "predator": "Predator"}


def load_torch_file(path: str | Path, what: str = "checkpoint"):
    """``torch.load(path, weights_only=True)`` on CPU (never unpickling anything but weights), with one
    clear error for a missing or unreadable file or one that needs other objects."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{what} {path}: no such file")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # corrupt, not a torch file, or unsafe pickle: one message naming the file
        reason = weights_only_refusal(exc, path, "tensors and plain containers of weights")
        if reason is not None:  # torch's own message is long and suggests weights_only=False
            raise CheckpointError(f"{what} {path}: {reason}") from None
        raise CheckpointError(f"{what} {path}: cannot be read as a torch state dict ({load_failure_detail(exc)})") from exc


def read_state_dict(source: str | Path | Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """A bare state dict, or one wrapped as ``{'model': ...}`` (official ``*.pth.tar``), read with
    ``weights_only=True``."""
    if isinstance(source, Mapping):
        state = source
        name = "state dict"
    else:
        name = str(source)
        state = load_torch_file(source)
    if isinstance(state, Mapping) and "model" in state and isinstance(state["model"], Mapping):
        state = state["model"]
    elif isinstance(state, Mapping) and isinstance(state.get("state_dict"), Mapping):
        state = state["state_dict"]
        if any(str(k).startswith("model.") for k in state):  # a Lightning checkpoint: the model's part
            state = {k[len("model."):]: v for k, v in state.items() if k.startswith("model.")}
        # else an official Predator snapshot ({"state_dict": ..., "optimizer": ..., ...})
    if not isinstance(state, Mapping) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise CheckpointError(f"checkpoint {name}: expected a state dict of tensors (optionally under 'model'), "
                              f"got {type(state).__name__}")
    return dict(state)


def _listing(items: list[str], limit: int = 8) -> str:
    shown = ", ".join(items[:limit])
    return shown + (f", ... ({len(items) - limit} more)" if len(items) > limit else "")


def fit_state_dict(state: Mapping[str, torch.Tensor], model: torch.nn.Module, *, rename=lambda key: key,
                   describe=lambda key: key, allow_missing: tuple[str, ...] = (), source: str = "checkpoint",
                   hint: str = "") -> dict[str, torch.Tensor]:
    """``state`` renamed into ``model``'s keys by ``rename`` (None: no counterpart); raise CheckpointError
    listing shape mismatches, missing keys (except those under ``allow_missing`` prefixes, named by
    ``describe``) and unexpected keys."""
    expected = model.state_dict()
    converted: dict[str, torch.Tensor] = {}
    unexpected: list[str] = []
    for key, value in state.items():
        ours = rename(key)
        if ours is None or ours not in expected:
            unexpected.append(key)
        else:
            converted[ours] = value
    missing = [k for k in expected if k not in converted and not (allow_missing and k.startswith(allow_missing))]
    mismatched = [f"{describe(k)}: checkpoint {tuple(v.shape)} vs model {tuple(expected[k].shape)}"
                  for k, v in converted.items() if v.shape != expected[k].shape]
    if unexpected or missing or mismatched:
        problems = []
        if mismatched:
            problems.append(f"{len(mismatched)} shape mismatches: {_listing(mismatched)}")
        if missing:
            problems.append(f"{len(missing)} model keys missing from the checkpoint: {_listing([describe(k) for k in missing])}")
        if unexpected:
            problems.append(f"{len(unexpected)} unexpected checkpoint keys: {_listing(unexpected)}")
        raise CheckpointError(f"{source} does not fit this model{hint}: " + "; ".join(problems))
    return converted


def convert_official_state_dict(official: Mapping[str, torch.Tensor], model: torch.nn.Module, layout: str = "geotransformer",
                                source: str = "checkpoint") -> dict[str, torch.Tensor]:
    """Rename an official state dict into ``model``'s keys; raise CheckpointError listing unexpected
    keys, missing keys and shape mismatches (under the official names)."""
    key_map = LAYOUTS[layout](model)
    hint = f" ({layout} layout)"
    for other, signs in _LAYOUT_SIGNS.items():
        if other != layout and any(k.startswith(signs) for k in official):
            hint += (f" - it looks like an official {_LAYOUT_NAMES[other]} checkpoint "
                     f"({'/'.join(sign + '*' for sign in signs)} keys); it needs model={other}")
            break
    return fit_state_dict(official, model, rename=key_map.to_ours, describe=lambda k: key_map.to_official(k) or k,
                          allow_missing=tuple(getattr(model, "external_weight_prefixes", ())),  # weights from elsewhere
                          source=source, hint=hint)


def load_official_checkpoint(model: torch.nn.Module, source: str | Path | Mapping[str, torch.Tensor],
                             layout: str = "geotransformer", name: str | None = None) -> None:
    """Load an official checkpoint into ``model`` (kernel points come from the checkpoint); ``name``
    names a state dict given as a mapping in messages (default: its path, or "state dict")."""
    name = name or (str(source) if isinstance(source, (str, Path)) else "state dict")
    state = source if isinstance(source, Mapping) and "model" not in source else read_state_dict(source)
    converted = convert_official_state_dict(state, model, layout, source=f"checkpoint {name}")
    # strict unless the model has parts whose weights come from elsewhere (checked above)
    model.load_state_dict(converted, strict=not getattr(model, "external_weight_prefixes", ()))


def export_official_state_dict(model: torch.nn.Module, layout: str = "geotransformer") -> dict[str, torch.Tensor]:
    """``model``'s state dict under the official key names (inverse of ``load_official_checkpoint``)."""
    key_map = LAYOUTS[layout](model)
    out = {}
    external = tuple(getattr(model, "external_weight_prefixes", ()))
    for key, value in model.state_dict().items():
        if external and key.startswith(external):
            continue
        official = key_map.to_official(key)
        if official is None:
            raise CheckpointError(f"model key {key} has no official counterpart in the {layout} layout")
        out[official] = value.detach().clone()
    return out
