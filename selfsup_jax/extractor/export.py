"""The feature extractor as a standard `jax.export` artifact that runs with JAX alone.

An exported extractor is three files side by side, named after one stem (`extractor` by default):

  extractor.jaxexport     `jax.export.Exported.serialize()` bytes: read them back with
                          `jax.export.deserialize`. The function is
                          `f(weights, images) -> {"keypoints", "descriptors", "scores"}`:
                            weights: {name: array}, the network's parameters flattened to names such as
                              "encoder/conv1_1/kernel" (exactly the arrays of the weights file);
                            images: (B, H, W, 3) uint8 RGB, B symbolic (any batch size, vmap-able),
                              H and W fixed to the model config's image size;
                            keypoints (B, N, 2) (u, v) pixels, descriptors (B, N, C), scores (B, N).
                          Lowered for the CPU and CUDA by default.
  extractor_weights.npz   the weights: one plain array per name (NumPy's .npz, no pickles).
  extractor.json          metadata: format, version, image size, N, C, batch symbol, platforms, the
                          model config and the size and digest of the two files above: a complete
                          artifact is one whose JSON names files that match it (`check_files`).

Embedding it in other JAX code needs neither this package nor Flax:

    exported = jax.export.deserialize(open("extractor.jaxexport", "rb").read())
    weights = dict(np.load("extractor_weights.npz"))
    features = jax.jit(exported.call)(weights, images)          # images (B, H, W, 3) uint8

`load_exported(path)` does the same with checks (file names, image size and dtype, digests), for a
single image or a batch. Weights travel as arguments, not as constants folded into the program, so
they are stored once, as plain arrays, and can be swapped for another training of the same config.
"""

from __future__ import annotations

import json
import pathlib
from collections.abc import Callable, Mapping, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from selfsup_jax import atomic
from selfsup_jax.plain import plain_config

FORMAT = "selfsup_jax.extractor"
VERSION = 2
STEM = "extractor"
FILENAME = STEM + ".json"  # the artifact's entry point: its metadata
MODULE_SUFFIX = ".jaxexport"
WEIGHTS_SUFFIX = "_weights.npz"
DEFAULT_PLATFORMS = ("cpu", "cuda")
BATCH_SYMBOL = "batch"
OUTPUTS = ("keypoints", "descriptors", "scores")


class ExportedFeatures(NamedTuple):
    """Output of a loaded extractor: keypoints (…, N, 2) (u, v) pixels, descriptors (…, N, C), scores (…, N);
    the leading batch axis is there when the input was a batch."""

    keypoints: jax.Array
    descriptors: jax.Array
    scores: jax.Array


class ArtifactPaths(NamedTuple):
    """The three files of one exported extractor."""

    meta: pathlib.Path
    module: pathlib.Path
    weights: pathlib.Path


def artifact_paths(path: str | pathlib.Path) -> ArtifactPaths:
    """The files of the artifact named by its JSON path, or by a folder holding `extractor.json`."""
    path = pathlib.Path(path)
    if path.is_dir():
        path = path / FILENAME
    if path.suffix != ".json":
        raise ValueError(f"{path}: an exported extractor is named by its .json file (or its folder)")
    stem = path.with_suffix("")
    return ArtifactPaths(path, stem.with_name(stem.name + MODULE_SUFFIX), stem.with_name(stem.name + WEIGHTS_SUFFIX))


def flatten_weights(params: Any) -> dict[str, np.ndarray]:
    """{"a/b/c": array} of a nested parameter mapping (the weights file's names)."""
    out: dict[str, np.ndarray] = {}

    def walk(node, prefix):
        if isinstance(node, Mapping):
            for key, value in node.items():
                if "/" in str(key):
                    raise ValueError(f"parameter name {key!r} contains '/'")
                walk(value, f"{prefix}{key}/")
        else:
            out[prefix[:-1]] = np.asarray(node)

    walk(params, "")
    return out


def unflatten_weights(weights: Mapping[str, Any]) -> dict:
    """The nested parameter mapping of flat "a/b/c" names (inverse of `flatten_weights`)."""
    tree: dict = {}
    for name, value in weights.items():
        *parents, leaf = name.split("/")
        node = tree
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = value
    return tree


def export_extractor(
    params: Any,
    config: Any,
    path: str | pathlib.Path,
    *,
    platforms: Sequence[str] = DEFAULT_PLATFORMS,
    overwrite: bool = False,
) -> pathlib.Path:
    """Serialises `extract_features(params, image, config)`, batched, for (B, H, W, 3) uint8 images.

    Args:
      params: network parameters (a nested mapping, as `FeatureNet.init(...)['params']`).
      config: model config; must name image_height and image_width (the artifact's fixed image size).
      path: the artifact's JSON file (`….json`) or a folder (then `extractor.json` in it); the module
        and weights files go beside it. Refused if any of the three exists unless `overwrite`.
      platforms: lowering platforms ('cpu', 'cuda', 'rocm', 'tpu'); lowering for a platform needs no
        device of that kind.
    Returns:
      The JSON path.
    """
    # Imported here, not at the top: loading an artifact (`load_exported`) must not import the model code.
    from selfsup_jax.extractor.inference import extract_features, image_shape

    files = artifact_paths(path)
    existing = [str(p) for p in files if p.exists()]
    if existing and not overwrite:
        raise FileExistsError(f"{', '.join(existing)}: already exists (pass overwrite=True to replace it)")
    height, width = image_shape(config)
    if not (height and width):
        raise ValueError("export_extractor: the model config needs image_height and image_width")
    weights = flatten_weights(params)

    def batched(flat_weights, images):
        tree = unflatten_weights(flat_weights)
        out = jax.vmap(lambda image: extract_features(tree, image, config))(images)
        return dict(zip(OUTPUTS, out))

    (batch,) = jax.export.symbolic_shape(BATCH_SYMBOL)
    specs = ({k: jax.ShapeDtypeStruct(v.shape, v.dtype) for k, v in weights.items()},
             jax.ShapeDtypeStruct((batch, height, width, 3), jnp.uint8))
    exported = jax.export.export(jax.jit(batched), platforms=tuple(platforms))(*specs)
    if exported.ordered_effects or exported.unordered_effects:
        raise ValueError("export_extractor: the extractor has side effects and cannot be exported")
    out = jax.tree_util.tree_unflatten(exported.out_tree, exported.out_avals)  # {name: aval}
    files.meta.parent.mkdir(parents=True, exist_ok=True)
    # All three are written to temporaries first and renamed together at the end (the JSON, which
    # names the others' digests, first): a failed write leaves the earlier artifact as it was, and a
    # kill between the renames leaves files that `check_files` reports as not matching.
    with atomic.atomic_path(files.module, suffix=MODULE_SUFFIX) as module_tmp, \
            atomic.atomic_path(files.weights, suffix=".npz") as weights_tmp, \
            atomic.atomic_path(files.meta, suffix=".json") as meta_tmp:
        pathlib.Path(module_tmp).write_bytes(bytes(exported.serialize()))
        np.savez(weights_tmp, **weights)
        meta = {
            "format": FORMAT,
            "version": VERSION,
            "image_height": height,
            "image_width": width,
            "num_keypoints": int(out["keypoints"].shape[1]),
            "descriptor_dim": int(out["descriptors"].shape[2]),
            "batch_symbol": BATCH_SYMBOL,
            "platforms": list(exported.platforms),
            "outputs": list(OUTPUTS),
            "module": {"file": files.module.name, **atomic.file_record(module_tmp)},
            "weights": {"file": files.weights.name, "count": len(weights), **atomic.file_record(weights_tmp)},
            "model_config": plain_config(config),
        }
        pathlib.Path(meta_tmp).write_text(json.dumps(meta, indent=1) + "\n")
    return files.meta


def read_meta(path: str | pathlib.Path) -> dict:
    """The metadata of an exported extractor (its JSON path or folder); a ValueError naming the file
    when it is not one."""
    meta_path = artifact_paths(path).meta
    if not meta_path.is_file():
        raise FileNotFoundError(f"{meta_path}: exported extractor not found")
    try:
        meta = json.loads(meta_path.read_text())
    except (ValueError, OSError) as e:  # UnicodeDecodeError is a ValueError
        raise ValueError(f"{meta_path}: not an exported extractor ({e})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        got = meta.get("format") if isinstance(meta, dict) else type(meta).__name__
        raise ValueError(f"{meta_path}: format is {got!r}, expected {FORMAT!r}")
    if meta.get("version") != VERSION:
        raise ValueError(f"{meta_path}: version {meta.get('version')!r}, this code reads version {VERSION}; "
                         "export the checkpoint again")
    return meta


def check_files(path: str | pathlib.Path) -> str | None:
    """Why the artifact's module or weights file does not match its JSON, or None when both do."""
    files = artifact_paths(path)
    meta = read_meta(files.meta)
    for part, file in (("module", files.module), ("weights", files.weights)):
        if not file.is_file():
            return f"{file} is missing"
        expected = meta.get(part) or {}
        if atomic.file_record(file) != {"size": expected.get("size"), "blake2b": expected.get("blake2b")}:
            return f"{file} does not match the digest in {files.meta.name} (changed or from another export)"
    return None


def load_exported(path: str | pathlib.Path) -> Callable[[Any], ExportedFeatures]:
    """Loads an exported extractor: returns `images -> ExportedFeatures` for one (H, W, 3) or a batch
    (B, H, W, 3) of uint8 RGB images.

    The files are checked against the JSON's digests first; a wrong-sized or wrong-typed image is a
    ValueError naming both sizes (checked before the call).
    """
    files = artifact_paths(path)
    meta = read_meta(files.meta)
    problem = check_files(files.meta)
    if problem:
        raise ValueError(f"{files.meta}: damaged artifact: {problem}")
    exported = jax.export.deserialize(bytearray(files.module.read_bytes()))
    with np.load(files.weights, allow_pickle=False) as data:
        weights = {name: jnp.asarray(data[name]) for name in data.files}
    call = jax.jit(exported.call)
    height, width = meta["image_height"], meta["image_width"]

    def extractor(images) -> ExportedFeatures:
        if not isinstance(images, jax.Array):
            images = np.asarray(images)
        single = images.ndim == 3
        if tuple(images.shape[-3:]) != (height, width, 3) or images.ndim not in (3, 4):
            raise ValueError(
                f"{files.meta}: images have shape {tuple(images.shape)} but the exported extractor takes "
                f"({height}, {width}, 3) or (B, {height}, {width}, 3), i.e. {width}x{height} (WxH) RGB"
            )
        if images.dtype != np.uint8:
            raise ValueError(f"{files.meta}: image dtype is {images.dtype}, the exported extractor takes uint8")
        out = call(weights, jnp.asarray(images)[None] if single else jnp.asarray(images))
        return ExportedFeatures(*(out[k][0] if single else out[k] for k in OUTPUTS))

    return extractor
