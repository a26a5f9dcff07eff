"""The feature extractor as a `jax.export` artifact that runs without the model code.

File format (one `.npz`, written atomically):
  module:      uint8 bytes of the exported StableHLO module (`Exported.mlir_module_serialized`) of the
               flat function `f(*param_leaves, image) -> (keypoints, descriptors, scores)`, image
               (H, W, 3) uint8 with H, W fixed to the model config's image_height / image_width
               (shapes are static in the artifact);
  param_XXXXX: the parameter leaves, in the order the module takes them;
  meta:        JSON: format, version, image size, num_keypoints, descriptor_dim, the input and output
               shapes/dtypes, the `Exported` fields needed to call the module (platforms,
               calling_convention_version, module_kept_var_idx, uses_global_constants) and the model
               config.

Why not `Exported.serialize()`: JAX's own serialisation needs the `flatbuffers` package, which is not
a dependency of this project. The module bytes are the part that matters (versioned, portable
StableHLO); `load_exported` rebuilds a callable `Exported` from them by exporting a trivial stand-in
with the same signature and replacing its module with the stored one (public fields only), so that
calling the artifact needs NumPy and JAX but not the network's code.

Parameters travel as arguments, not as constants folded into the program, so the weights are stored
once, as plain arrays. Lowered for the CPU by default; pass e.g. platforms=('cpu', 'cuda') for a
multi-platform file.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from selfsup_jax import atomic
from selfsup_jax.plain import plain_config

FORMAT = "selfsup_jax.extractor"
VERSION = 1
FILENAME = "extractor.npz"


class ExportedFeatures(NamedTuple):
    """Output of a loaded extractor: keypoints (N, 2) (u, v) pixels, descriptors (N, C), scores (N,)."""

    keypoints: jax.Array
    descriptors: jax.Array
    scores: jax.Array


def export_extractor(
    params: Any,
    config: Any,
    path: str | pathlib.Path,
    *,
    platforms: Sequence[str] = ("cpu",),
    overwrite: bool = False,
) -> pathlib.Path:
    """Serialises `extract_features(params, image, config)` for (H, W, 3) uint8 images.

    Args:
      params: network parameters.
      config: model config; must name image_height and image_width (the artifact's fixed input size).
      path: output file (`.npz`); refused if it exists unless `overwrite`.
      platforms: lowering platforms ('cpu', 'cuda', 'rocm', 'tpu').
    Returns:
      The path written.
    """
    # Imported here, not at the top: loading an artifact (`load_exported`) must not import the model code.
    from selfsup_jax.extractor.inference import extract_features, image_shape

    path = pathlib.Path(path)
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path}: already exists (pass overwrite=True to replace it)")
    height, width = image_shape(config)
    if not (height and width):
        raise ValueError("export_extractor: the model config needs image_height and image_width")

    def fn(p, image):
        return tuple(extract_features(p, image, config))

    leaves, treedef = jax.tree_util.tree_flatten(params)

    def flat_fn(*args):
        return tuple(extract_features(jax.tree_util.tree_unflatten(treedef, args[:-1]), args[-1], config))

    specs = [jax.ShapeDtypeStruct(np.shape(x), jnp.result_type(x)) for x in leaves]
    specs.append(jax.ShapeDtypeStruct((height, width, 3), jnp.uint8))
    exported = jax.export.export(jax.jit(flat_fn), platforms=tuple(platforms))(*specs)
    keypoints_aval, descriptors_aval, _ = exported.out_avals
    meta = {
        "format": FORMAT,
        "version": VERSION,
        "image_height": height,
        "image_width": width,
        "num_keypoints": int(keypoints_aval.shape[0]),
        "descriptor_dim": int(descriptors_aval.shape[1]),
        "inputs": [_aval_json(a) for a in exported.in_avals],
        "outputs": [_aval_json(a) for a in exported.out_avals],
        "platforms": list(exported.platforms),
        "calling_convention_version": int(exported.calling_convention_version),
        "module_kept_var_idx": [int(i) for i in exported.module_kept_var_idx],
        "uses_global_constants": bool(exported.uses_global_constants),
        "model_config": plain_config(config),
    }
    if exported.ordered_effects or exported.unordered_effects:
        raise ValueError("export_extractor: the extractor has side effects and cannot be exported")
    arrays = {
        "module": np.frombuffer(bytes(exported.mlir_module_serialized), dtype=np.uint8),
        "meta": np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8),
    }
    for i, leaf in enumerate(leaves):
        arrays[f"param_{i:05d}"] = np.asarray(leaf)
    with atomic.atomic_path(path, suffix=".npz") as tmp:
        np.savez(tmp, **arrays)
    return path


def _aval_json(aval) -> dict:
    return {"shape": [int(d) for d in aval.shape], "dtype": str(aval.dtype)}


def read_meta(path: str | pathlib.Path) -> dict:
    """The metadata of an exported extractor file."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: exported extractor not found")
    try:
        with np.load(path) as data:
            meta = json.loads(bytes(data["meta"]).decode())
    except (KeyError, ValueError, OSError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: not an exported extractor ({e})") from None
    if meta.get("format") != FORMAT:
        raise ValueError(f"{path}: format is {meta.get('format')!r}, expected {FORMAT!r}")
    return meta


def _rebuild(module: bytes, meta: dict) -> jax.export.Exported:
    """A callable `Exported` for a stored module: a stand-in of the same signature, module swapped in."""
    inputs = [jax.ShapeDtypeStruct(tuple(a["shape"]), jnp.dtype(a["dtype"])) for a in meta["inputs"]]
    outputs = [jax.ShapeDtypeStruct(tuple(a["shape"]), jnp.dtype(a["dtype"])) for a in meta["outputs"]]

    def stand_in(*args):
        return tuple(jnp.zeros(o.shape, o.dtype) for o in outputs)

    template = jax.export.export(jax.jit(stand_in), platforms=tuple(meta["platforms"]))(*inputs)
    return dataclasses.replace(
        template,
        fun_name="selfsup_jax_extractor",
        mlir_module_serialized=module,
        calling_convention_version=meta["calling_convention_version"],
        module_kept_var_idx=tuple(meta["module_kept_var_idx"]),
        uses_global_constants=meta["uses_global_constants"],
    )


def load_exported(path: str | pathlib.Path) -> Callable[[Any], ExportedFeatures]:
    """Loads an exported extractor: returns `image (H, W, 3) uint8 -> ExportedFeatures`.

    A wrong-sized or wrong-typed image is a ValueError naming both sizes (checked before the call).
    """
    path = pathlib.Path(path)
    meta = read_meta(path)
    with np.load(path) as data:
        module = data["module"].tobytes()
        num_params = sum(1 for name in data.files if name.startswith("param_"))
        leaves = [jnp.asarray(data[f"param_{i:05d}"]) for i in range(num_params)]
    if num_params != len(meta["inputs"]) - 1:
        raise ValueError(f"{path}: holds {num_params} parameter arrays, the module takes {len(meta['inputs']) - 1}")
    exported = _rebuild(module, meta)
    call = jax.jit(exported.call)
    height, width = meta["image_height"], meta["image_width"]

    def extractor(image) -> ExportedFeatures:
        if not isinstance(image, jax.Array):
            image = np.asarray(image)
        if tuple(image.shape) != (height, width, 3):
            raise ValueError(
                f"{path}: image has shape {tuple(image.shape)} but the exported extractor takes "
                f"({height}, {width}, 3), i.e. {width}x{height} (WxH) RGB"
            )
        if image.dtype != np.uint8:
            raise ValueError(f"{path}: image dtype is {image.dtype}, the exported extractor takes uint8")
        return ExportedFeatures(*call(*leaves, jnp.asarray(image)))

    return extractor
