"""Translate an official GeoTransformer experiment config (as in a fixture's ``config.json``) into the
plugin configs of :class:`~coff.models.geotransformer.GeoTransformerModel`."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any


def _section(config: Mapping[str, Any], name: str, source: str, alias: str | None = None) -> Mapping[str, Any]:
    """``config[name]`` (or ``config[alias]``: CoFF's config says ``kpconv`` / ``geotrans``)."""
    for key in (name, alias):
        if key is not None and key in config:
            return config[key]
    raise ValueError(f"{source}: missing section '{name}' (found: {sorted(config)})")


def geotransformer_model_config(config: Mapping[str, Any], source: str = "config") -> dict[str, Any]:
    """Keyword arguments for ``GeoTransformerModel`` from the official config layout."""
    backbone = _section(config, "backbone", source, alias="kpconv")
    model = _section(config, "model", source)
    coarse = _section(config, "coarse_matching", source)
    geo = _section(config, "geotransformer", source, alias="geotrans")
    fine = _section(config, "fine_matching", source)
    limits = config.get("pipeline", {}).get("neighbor_limits")
    if limits is None:
        raise ValueError(f"{source}: missing pipeline.neighbor_limits (the per-level neighbour caps)")
    return {
        "pyramid": {
            "num_stages": backbone["num_stages"],
            "voxel_size": backbone["init_voxel_size"],
            "base_radius": backbone["base_radius"],
            "neighbor_limits": list(limits),
        },
        "backbone": {
            "name": "kpconv_fpn",
            "input_dim": backbone["input_dim"],
            "output_dim": backbone["output_dim"],
            "init_dim": backbone["init_dim"],
            "num_stages": backbone["num_stages"],
            "voxel_size": backbone["init_voxel_size"],
            "base_radius": backbone["base_radius"],
            "base_sigma": backbone["base_sigma"],
            "kernel_size": backbone["kernel_size"],
            "group_norm": backbone["group_norm"],
        },
        "matcher": {
            "name": "geotransformer",
            "input_dim": geo["input_dim"],
            "hidden_dim": geo["hidden_dim"],
            "output_dim": geo["output_dim"],
            "num_heads": geo["num_heads"],
            "blocks": list(geo["blocks"]),
            "sigma_d": geo["sigma_d"],
            "sigma_a": geo["sigma_a"],
            "angle_k": geo["angle_k"],
            "reduction_a": geo["reduction_a"],
            "num_points_in_patch": model["num_points_in_patch"],
            "num_sinkhorn_iterations": model["num_sinkhorn_iterations"],
            "num_correspondences": coarse["num_correspondences"],
            "dual_normalization": coarse["dual_normalization"],
            "topk": fine["topk"],
            "confidence_threshold": fine["confidence_threshold"],
            "mutual": fine["mutual"],
            "use_dustbin": fine["use_dustbin"],
            "use_global_score": fine["use_global_score"],
        },
        "estimator": {
            "name": "lgr",
            "acceptance_radius": fine["acceptance_radius"],
            "correspondence_threshold": fine["correspondence_threshold"],
            "correspondence_limit": fine["correspondence_limit"],
            "num_refinement_steps": fine["num_refinement_steps"],
        },
    }


def coff_model_config(config: Mapping[str, Any], source: str = "config") -> dict[str, Any]:
    """Keyword arguments for ``CoFFModel`` from the official CoFF config, in the official test mode:
    fusion of the ground-truth superpoint pairs (``select=oracle_gt``, SPEC 17.1)."""
    patchnet = _section(config, "patchnet", source)
    kwargs = geotransformer_model_config(config, source)
    kwargs.update(
        patch_encoder={"name": "lcd_patchnet", "embedding_size": patchnet.get("embedding_size", 256)},
        fusion={"name": "linear_concat", "geometric_dim": kwargs["matcher"]["output_dim"],
                "image_dim": patchnet.get("embedding_size", 256), "output_dim": kwargs["matcher"]["output_dim"]},
        select="oracle_gt",
        pixel_features=kwargs["backbone"]["input_dim"] == 129,
        matching_radius=matching_radius(config),
    )
    return kwargs


def is_coff_config(config: Mapping[str, Any]) -> bool:
    return "patchnet" in config


def matching_radius(config: Mapping[str, Any]) -> float:
    """Radius of the ground-truth superpoint correspondences (SPEC 8.2)."""
    return float(config.get("model", {}).get("ground_truth_matching_radius", 0.05))


def is_predator_config(config: Mapping[str, Any]) -> bool:
    """A Predator fixture's config.json (``config_flat_as_load_config_returns``: the official flat config)."""
    return "config_flat_as_load_config_returns" in config


def predator_model_config(config: Mapping[str, Any], source: str = "config") -> dict[str, Any]:
    """Keyword arguments for ``PredatorModel`` from a Predator fixture's config.json: the official
    flat config, the neighbour limits used, and the evaluation's sampling and RANSAC settings."""
    flat = _section(config, "config_flat_as_load_config_returns", source)
    limits = config.get("neighbor_limits_used")
    if limits is None:
        raise ValueError(f"{source}: missing neighbor_limits_used (the per-level neighbour caps)")
    registration = config.get("registration", {})
    voxel = flat["first_subsampling_dl"]
    return {
        "pyramid": {"num_stages": flat["num_layers"], "voxel_size": voxel, "base_radius": flat["conv_radius"],
                    "neighbor_limits": list(limits)},
        "backbone": {
            "name": "predator", "input_dim": flat["in_feats_dim"], "init_dim": flat["first_feats_dim"] // 2,
            "num_stages": flat["num_layers"], "voxel_size": voxel, "base_radius": flat["conv_radius"],
            "base_sigma": flat["KP_extent"], "kernel_size": flat["num_kernel_points"], "gnn_dim": flat["gnn_feats_dim"],
            "gnn_layers": list(flat["nets"]), "num_heads": flat["num_head"], "edge_k": flat["dgcnn_k"],
            "output_dim": flat["final_feats_dim"],
        },
        "matcher": {"name": "predator_sampling", "num_points": int(registration.get("n_points_used_here", 5000)), "seed": 0},
        # SPEC_PREDATOR 5: Open3D >= 0.12 reads (50000, 1000) as 50000 iterations at confidence 1
        "estimator": {"name": "ransac", "distance_threshold": 0.05, "max_iterations": 50000, "confidence": 1.0,
                      "ransac_n": 3, "seed": 0, "edge_length_threshold": 0.9, "refine_iterations": 0},
    }
