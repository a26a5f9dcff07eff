"""ImageNet VGG16 weights for the encoder, from a local file (nothing is ever downloaded).

File format (`.npz`): 26 arrays named `conv{block}_{layer}/kernel` (3, 3, in, out) HWIO float32 and
`conv{block}_{layer}/bias` (out,), for the 13 conv layers conv1_1 ... conv5_3, the layout of
`unet.VGG16Encoder`. The network must have width 1.0 and `imagenet_normalize=True` (torchvision's
VGG16 expects RGB input standardised with the ImageNet mean/std).

Converting torchvision's VGG16 (the state dict of `torchvision.models.vgg16(weights=...)`, e.g. the
file `vgg16-397923af.pth` from torchvision's model zoo, obtained by the user):

    python -m selfsup_jax.features.pretrained --torch-state-dict=vgg16-397923af.pth --out=vgg16.npz

torch is needed for that command only (to read the .pth file); it is not a project dependency. The
conversion maps `features.{0,2,5,7,10,12,14,17,19,21,24,26,28}.{weight,bias}` in that order to
conv1_1 ... conv5_3 and transposes each weight from OIHW to HWIO; both are cross-correlations with
the same kernel orientation, so no spatial flip is needed.

`save_weights` (atomic write), `read_weights` (names, shapes and finiteness checked, errors naming the
file and the array) and `read_torch_state_dict` serve the other converted weights too
(`features.superpoint`).
"""

from __future__ import annotations

import argparse
import os
import pathlib
import sys
import tempfile
from typing import Any, Mapping

import jax.numpy as jnp
import numpy as np

from selfsup_jax.features import unet

LAYER_NAMES: tuple[str, ...] = tuple(
    f"conv{b}_{layer}"
    for b, layers in enumerate(unet.VGG16_BLOCKS, start=1)
    for layer in range(1, len(layers) + 1)
)
# Indices of the Conv2d modules in torchvision's `vgg16().features` (ReLUs and pools in between).
TORCHVISION_CONV_INDICES: tuple[int, ...] = (0, 2, 5, 7, 10, 12, 14, 17, 19, 21, 24, 26, 28)


def convert_torchvision_state_dict(state_dict: Mapping[str, Any]) -> dict[str, np.ndarray]:
    """torchvision VGG16 state dict -> the `.npz` layout (HWIO kernels).

    Args:
      state_dict: name -> array (numpy or anything `np.asarray` accepts), holding at least
        `features.{i}.weight` (out, in, 3, 3) OIHW and `features.{i}.bias` (out,) for the 13 conv
        layers; the classifier entries are ignored.

    Returns:
      {'conv1_1/kernel': (3, 3, in, out) float32, 'conv1_1/bias': (out,) float32, ...}.
    """
    weights = {}
    for name, index in zip(LAYER_NAMES, TORCHVISION_CONV_INDICES):
        weight_key, bias_key = f"features.{index}.weight", f"features.{index}.bias"
        for key in (weight_key, bias_key):
            if key not in state_dict:
                raise KeyError(f"torchvision VGG16 state dict lacks '{key}' (for layer {name})")
        weight = np.asarray(state_dict[weight_key], dtype=np.float32)
        bias = np.asarray(state_dict[bias_key], dtype=np.float32)
        if weight.ndim != 4 or weight.shape[2:] != (3, 3) or bias.shape != (weight.shape[0],):
            raise ValueError(
                f"'{weight_key}' / '{bias_key}' (layer {name}) have shapes {weight.shape} / "
                f"{bias.shape}, expected (out, in, 3, 3) OIHW and (out,)"
            )
        weights[f"{name}/kernel"] = np.ascontiguousarray(weight.transpose(2, 3, 1, 0))
        weights[f"{name}/bias"] = bias
    return weights


def save_weights(weights: Mapping[str, np.ndarray], path: str | os.PathLike, overwrite: bool = False) -> None:
    """Write converted weights to `path` (.npz) atomically; refuses to overwrite unless asked."""
    path = pathlib.Path(path)
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path} exists; pass overwrite=True (--overwrite) to replace it")
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez(f, **weights)
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise


def read_weights(path: str | os.PathLike, expected: Mapping[str, tuple[int, ...]], what: str,
                 hint: str = "") -> dict[str, np.ndarray]:
    """The arrays of a converted weights file, checked against the network they are for.

    Args:
      path: `.npz` file.
      expected: array name -> shape; the file must hold each (other arrays are ignored).
      what: the weights' name in error messages ('VGG16', 'SuperPoint').
      hint: appended to a shape error (how to get matching shapes).

    Returns:
      {name: array} for the names of `expected`, all finite and of their expected shapes.
    """
    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what} weights file not found: {path}")
    try:
        archive = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as e:
        raise ValueError(f"cannot read {what} weights file {path}: {e}") from e
    if not isinstance(archive, np.lib.npyio.NpzFile):
        raise ValueError(f"{what} weights file {path} is not an .npz archive")
    out = {}
    with archive:
        for key, shape in expected.items():
            if key not in archive.files:
                raise KeyError(f"{path}: no array '{key}'")
            value = archive[key]
            if value.shape != tuple(shape):
                raise ValueError(f"{path}: '{key}' has shape {value.shape}, expected {tuple(shape)}{hint}")
            if not np.all(np.isfinite(value)):
                raise ValueError(f"{path}: '{key}' contains non-finite values")
            out[key] = value
    return out


def load_vgg16_weights(path: str | os.PathLike, params: Mapping[str, Any]) -> dict[str, Any]:
    """Replace the encoder's conv parameters with the VGG16 weights in `path`.

    Args:
      path: `.npz` file in the layout above.
      params: `FeatureNet` parameters, either the variables dict {'params': {...}} or its 'params'
        entry; the encoder lives under 'encoder'.

    Returns:
      A new parameter tree of the same structure (the input is not modified); decoders untouched.
    """
    wrapped = "params" in params
    tree = params["params"] if wrapped else params
    if "encoder" not in tree:
        raise KeyError(f"parameters have no 'encoder' entry (top-level keys: {sorted(tree)})")
    encoder = dict(tree["encoder"])
    for name in LAYER_NAMES:
        if name not in encoder:
            raise KeyError(f"encoder parameters have no layer '{name}'")
    expected = {f"{name}/{kind}": tuple(encoder[name][kind].shape)
                for name in LAYER_NAMES for kind in ("kernel", "bias")}
    weights = read_weights(path, expected, "VGG16",
                           " (the network's; pretrained VGG16 weights need FeatureNet width 1.0)")
    for name in LAYER_NAMES:
        layer = dict(encoder[name])
        for kind in ("kernel", "bias"):
            layer[kind] = jnp.asarray(weights[f"{name}/{kind}"], dtype=layer[kind].dtype)
        encoder[name] = layer
    new_tree = {**tree, "encoder": encoder}
    return {**params, "params": new_tree} if wrapped else new_tree


def read_torch_state_dict(path: pathlib.Path) -> dict[str, np.ndarray]:
    """The tensors of a PyTorch state dict file (.pth) as numpy arrays (needs torch, imported here only)."""
    try:
        import torch  # Only this command needs torch, to unpickle the .pth file.
    except ImportError:
        raise SystemExit(
            "reading a PyTorch .pth file needs PyTorch, which is not a dependency of this project; "
            "install it in a separate environment (pip install torch) to run this conversion"
        ) from None
    state = torch.load(path, map_location="cpu", weights_only=True)
    if isinstance(state, dict) and "state_dict" in state:
        state = state["state_dict"]
    if not isinstance(state, dict):
        raise SystemExit(f"{path}: expected a state dict, got {type(state).__name__}")
    return {k: v.detach().cpu().numpy() for k, v in state.items() if hasattr(v, "detach")}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m selfsup_jax.features.pretrained",
        description="Convert a torchvision VGG16 state dict (.pth) into the encoder's .npz weights.",
    )
    parser.add_argument("--torch-state-dict", required=True, type=pathlib.Path, help="input .pth file")
    parser.add_argument("--out", required=True, type=pathlib.Path, help="output .npz file")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing output file")
    args = parser.parse_args(argv)
    if not args.torch_state_dict.is_file():
        raise SystemExit(f"input file not found: {args.torch_state_dict}")
    if args.out.exists() and not args.overwrite:
        raise SystemExit(f"{args.out} exists; pass --overwrite to replace it")
    weights = convert_torchvision_state_dict(read_torch_state_dict(args.torch_state_dict))
    save_weights(weights, args.out, overwrite=args.overwrite)
    print(f"wrote {len(weights) // 2} conv layers to {args.out}", file=sys.stderr)


if __name__ == "__main__":
    main()
