"""The methods of the table: the identity, the learned features and the classical baselines.

Every method goes through the same stereo + RANSAC pipeline (`localization.localize`); frames are
batched to one padded shape so that each method compiles once. 'learned' matches densely over the
map frame's descriptor maps (or sparsely, `learned_sparse`); 'orb', 'sift', 'akaze' (optionally
'name:budget') match in OpenCV; 'superpoint' (optionally 'superpoint:budget') is the published
SuperPoint network (`features.superpoint`, weights from the file `config.superpoint.weights`), its
keypoints matched like SIFT's. The identity ("identity (no motion)") is the estimate T_map_live = I on
every frame: success on every frame, 0 inliers; it needs no features.
"""

from __future__ import annotations

import dataclasses
import functools
import os
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from selfsup_jax.evaluation.errors import EvaluationError
from selfsup_jax.extractor.inference import MIRROR_MODES, make_extractor
from selfsup_jax.features import superpoint
from selfsup_jax.localization import classical
from selfsup_jax.localization.localize import (
    LocalizationSettings,
    correspondences,
    dense_correspondences,
    gate_by_prior,
    keypoint_points,
    pose_from_correspondences,
    sparse_correspondences,
)

# The trivial "no motion" answer, evaluated on every pair and association next to the methods.
IDENTITY, IDENTITY_LABEL = "identity", "identity (no motion)"


def _pad_batch(arrays: Sequence[np.ndarray], size: int) -> np.ndarray:
    """Stacks up to `size` arrays, repeating the last so every batch has one shape (one compile)."""
    items = list(arrays) + [arrays[-1]] * (size - len(arrays))
    return np.stack(items)


def _with_pose(c, camera, key, settings, prior):
    """(PoseEstimate, Correspondences) of one frame's correspondences."""
    return pose_from_correspondences(c, camera, key, settings, prior), c


@functools.partial(jax.jit, static_argnames=("settings",))
def _localize_batch(map_f, live_f, map_d, live_d, camera, keys, priors=None, *, settings):
    """`localize` over a batch of (map, live) frames: every argument but camera has a leading (B,),
    each frame with its prior T_map_live (B, 4, 4) when `priors` is given. Returns (PoseEstimate,
    Correspondences), batched."""
    # priors=None is an empty pytree: vmap hands each frame None.
    one = lambda m, l, md, ld, k, p: _with_pose(sparse_correspondences(m, l, md, ld, camera, settings, p), camera, k,
                                                settings, p)
    return jax.vmap(one)(map_f, live_f, map_d, live_d, keys, priors)


@functools.partial(jax.jit, static_argnames=("settings", "temperature", "eps"))
def _localize_dense_batch(map_f, live_f, map_d, live_d, camera, keys, priors=None, *, settings, temperature, eps):
    """`localize_dense` over a batch of (map, live) frames (leading (B,) on all but camera), each with
    its prior T_map_live (B, 4, 4) when `priors` is given. Returns (PoseEstimate, Correspondences)."""
    one = lambda m, l, md, ld, k, p: _with_pose(
        dense_correspondences(m, l, md, ld, camera, settings, temperature, eps, p), camera, k, settings, p)
    return jax.vmap(one)(map_f, live_f, map_d, live_d, keys, priors)


@functools.partial(jax.jit, static_argnames=("settings",))
def _classical_batch(map_kp, live_kp, matches, map_d, live_d, camera, keys, priors=None, *, settings):
    """Classical matches through the shared pipeline, batched: (B, K, 2) keypoints, (B, K) matches;
    with `priors` (B, 4, 4), only matches near their predicted map pixel are kept (`prior_gate`).
    Returns (PoseEstimate, Correspondences)."""

    def one(map_kp, live_kp, matches, map_d, live_d, key, prior):
        live_pts, live_valid = keypoint_points(live_kp, live_d, camera, settings)
        map_pts, map_valid = keypoint_points(map_kp, map_d, camera, settings)
        matches = gate_by_prior(matches, map_kp, live_kp, live_pts, live_valid, prior, camera, settings)
        weights = jnp.ones(live_kp.shape[:1], jnp.float32)
        c = correspondences(live_pts, live_valid, map_pts, map_valid, matches, weights, settings)
        return _with_pose(c, camera, key, settings, prior)

    return jax.vmap(one)(map_kp, live_kp, matches, map_d, live_d, keys, priors)


LEARNED_SPECS = ("learned", "learned_sparse")
SUPERPOINT = "superpoint"


class LearnedMethod:
    """The network's features (`inference.make_extractor`), matched by `settings.matcher`.

    'dense' (`localize.localize_dense`): map frames keep their descriptor block maps
    (`inference.DenseFeatures`) and every live keypoint is searched over them; 'sparse'
    (`localize.localize`): mutual nearest neighbours between the two frames' keypoints.
    """

    name = "learned"

    def __init__(self, params: Any, model_config: Any, settings: LocalizationSettings, batch_size: int):
        self.dense = settings.matcher == "dense"
        self.extractor = make_extractor(params, model_config)
        self.dense_extractor = make_extractor(params, model_config, dense=True) if self.dense else None
        self.temperature = float(settings.dense_temperature or model_config.get("matching_temperature", 0.01))
        self.eps = float(model_config.get("descriptor_eps", 1e-6))
        self.settings, self.batch_size = settings, batch_size

    def features(self, images: Sequence[np.ndarray], keys: Sequence[Any] = ()) -> list:
        # Map keyframes (keys ('map', k)) keep their block maps for dense matching; live frames too when
        # the cycle check searches back over them.
        keep_maps = self.dense and keys and (keys[0][0] == "map" or self.settings.cycle_check_px > 0)
        extractor = self.dense_extractor if keep_maps else self.extractor
        out = []
        for start in range(0, len(images), self.batch_size):
            chunk = images[start:start + self.batch_size]
            f = jax.device_get(extractor(_pad_batch(chunk, self.batch_size)))
            out.extend(jax.tree_util.tree_map(lambda x, i=i: x[i], f) for i in range(len(chunk)))
        return out

    def localize(self, map_features, live_features, map_disp, live_disp, camera, keys, priors=None, settings=None,
                 batch_size=None, with_correspondences=False):
        """Batched localization, padded to `batch_size` frames (None: the method's); `priors`: optional
        (4, 4) T_map_live per frame (`localize_dense(prior=...)`); `settings` replaces the method's own.
        Returns the batched PoseEstimate, with its `localize.Correspondences` when `with_correspondences`."""
        settings = settings or self.settings
        b = batch_size or self.batch_size
        stack = lambda fs: jax.tree_util.tree_map(lambda *xs: _pad_batch(xs, b), *fs)
        args = (stack(map_features), stack(live_features), _pad_batch(map_disp, b), _pad_batch(live_disp, b),
                camera, _pad_batch(keys, b), None if priors is None else _pad_batch(priors, b).astype(np.float32))
        if self.dense:
            out = _localize_dense_batch(*args, settings=settings, temperature=self.temperature, eps=self.eps)
        else:
            out = _localize_batch(*args, settings=settings)
        return jax.device_get(out if with_correspondences else out[0])


class ClassicalMethod:
    """OpenCV keypoints and matching, then `keypoint_points` + `pose_from_matches`.

    Variants of one detector ('sift', 'sift:128') share its detections: the detector runs once per
    image with the largest budget and a variant keeps the strongest `max_keypoints` of them (OpenCV
    ranks its own `nfeatures` the same way, by response). Subclasses change `_detect` and `_match`.
    """

    def __init__(self, spec: str, settings: LocalizationSettings, max_keypoints: int, ratio: float,
                 batch_size: int, shared: dict):
        method, _, budget = spec.partition(":")
        self.name, self.method = spec, method
        self.max_keypoints = int(budget) if budget else int(max_keypoints)
        self.shared = shared  # {'budget': int, 'detector': cv2.Feature2D, 'cache': {key: ClassicalFeatures}}
        self.settings, self.ratio, self.batch_size = settings, ratio, batch_size

    def _detect(self, images: Sequence[np.ndarray]) -> list[classical.ClassicalFeatures]:
        """Detections of (H, W, 3) uint8 RGB images at the shared (largest) budget."""
        budget = self.shared["budget"]
        if "detector" not in self.shared:
            self.shared["detector"] = classical.make_detector(self.method, budget)
        return [classical.detect(self.method, self.shared["detector"], image, budget) for image in images]

    def _match(self, live: classical.ClassicalFeatures, map_: classical.ClassicalFeatures) -> np.ndarray:
        return classical.match(self.method, live, map_, self.ratio)

    def features(self, images: Sequence[np.ndarray], keys: Sequence[Any]) -> list:
        cache = self.shared["cache"]
        todo = {key: image for image, key in zip(images, keys) if key not in cache}
        cache.update(zip(todo, self._detect(list(todo.values()))))
        k = self.max_keypoints
        return [classical.ClassicalFeatures(cache[key].keypoints[:k], cache[key].descriptors[:k],
                                            min(cache[key].count, k)) for key in keys]

    def localize(self, map_features, live_features, map_disp, live_disp, camera, keys, priors=None, settings=None,
                 batch_size=None, with_correspondences=False):
        """As `LearnedMethod.localize`; with `priors`, only matches near their predicted pixel count."""
        matches = [self._match(live, map_) for map_, live in zip(map_features, live_features)]
        b = batch_size or self.batch_size
        out = jax.device_get(_classical_batch(
            _pad_batch([f.keypoints for f in map_features], b), _pad_batch([f.keypoints for f in live_features], b),
            _pad_batch(matches, b), _pad_batch(map_disp, b), _pad_batch(live_disp, b), camera, _pad_batch(keys, b),
            None if priors is None else _pad_batch(priors, b).astype(np.float32), settings=settings or self.settings))
        return out if with_correspondences else out[0]


class SuperPointMethod(ClassicalMethod):
    """SuperPoint keypoints and descriptors (`superpoint.detect` on the grey image in [0, 1]), matched as
    SIFT's are (L2, ratio test both ways, mutual check), then the classical pipeline.

    `shared['detector']` holds the network's variables and keypoint settings; frames go through the
    network in batches of `batch_size`, the last one padded, so that it compiles once.
    """

    def _detect(self, images: Sequence[np.ndarray]) -> list[classical.ClassicalFeatures]:
        variables, detector_settings = self.shared["detector"]
        out = []
        for start in range(0, len(images), self.batch_size):
            chunk = images[start:start + self.batch_size]
            grey = _pad_batch([classical.grey(image) for image in chunk], self.batch_size)
            f = superpoint.detect(variables, grey.astype(np.float32) / 255.0, self.shared["budget"],
                                  detector_settings)
            out.extend(classical.ClassicalFeatures(f.keypoints[i], f.descriptors[i], int(f.counts[i]))
                       for i in range(len(chunk)))
        return out

    def _match(self, live: classical.ClassicalFeatures, map_: classical.ClassicalFeatures) -> np.ndarray:
        return classical.match_descriptors(live, map_, self.ratio, "l2")


def _superpoint_detector(config: Any) -> tuple[Any, superpoint.SuperPointSettings] | str:
    """(variables, settings) from `config.superpoint`, or the reason SuperPoint is unavailable (no file)."""
    path = str(config.superpoint.weights)
    if not path:
        return ("no weights: set config field 'superpoint.weights' to superpoint_v1.pth converted with "
                "python -m selfsup_jax.features.superpoint (README)")
    if not os.path.isfile(path):
        return f"weights file not found: {path} (config field 'superpoint.weights')"
    try:
        variables = superpoint.load_superpoint(path)
    except (KeyError, ValueError) as e:
        raise EvaluationError(f"config field 'superpoint.weights': {e}") from e
    settings = superpoint.SuperPointSettings(threshold=float(config.superpoint.threshold),
                                             nms_radius=int(config.superpoint.nms_radius),
                                             border=int(config.superpoint.border))
    return variables, settings


def evaluation_model_config(model_config: Any, divisor: int, mirror: str = "") -> Any:
    """The model config the learned features are extracted with: keypoint cells of side
    model.cell_size / `divisor` (config field 'learned_cell_divisor', a divisor of the cell size), so
    divisor² times the keypoints the network was trained with, from the same network and descriptor
    maps. 1 = as trained.

    The spatial softmax picks one keypoint per cell from the network's per-pixel logits, so smaller
    cells than in training are only more keypoints of the same features (BUILD_NOTES, "Night: more
    keypoints from the same network").

    `mirror` (config field 'learned_mirror'): '' the network alone, 'mean' or 'concat' with the
    mirrored image as well (`inference.extract_features`; BUILD_NOTES, "Night: a mirror-symmetric
    network").
    """
    divisor = int(divisor)
    cell = int(model_config.get("cell_size", 16))
    if divisor < 1 or cell % divisor:
        raise EvaluationError(f"config field 'learned_cell_divisor' must be a divisor of the training's "
                              f"model.cell_size ({cell}; 1 = its cells), got {divisor}")
    if mirror not in MIRROR_MODES:
        raise EvaluationError(f"config field 'learned_mirror' must be one of {MIRROR_MODES}, got {mirror!r}")
    if divisor == 1 and not mirror:
        return model_config
    changes = {"cell_size": cell // divisor} | ({"mirror": mirror} if mirror else {})
    if isinstance(model_config, dict):
        return {**model_config, **changes}
    out = model_config.copy_and_resolve_references()
    with out.unlocked():
        for name, value in changes.items():
            setattr(out, name, value)
    return out


def learned_model_config(config: Any, model_config: Any) -> Any:
    """`evaluation_model_config` of a network's model config with an evaluation config's
    `learned_cell_divisor` and `learned_mirror` (1 and '' where it has none)."""
    return evaluation_model_config(model_config, int(config.get("learned_cell_divisor", 1)),
                                   str(config.get("learned_mirror", "")))


def build_methods(config: Any, settings: LocalizationSettings, learned: dict[str, tuple[Any, Any]]):
    """Method objects by name, in table order (unavailable ones map to the reason, a str), and the
    detection caches shared by the variants of each classical detector and of SuperPoint ({method: {...}}).

    'learned' in `config.methods` stands for every entry of `learned` ({name: (params, model config)}),
    its keypoints in cells of `config.learned_cell_divisor`, with `config.learned_mirror`
    (`learned_model_config`), matched with
    `settings.matcher`; 'learned_sparse' adds a row '<name>_sparse' per entry with
    mutual-nearest-neighbour matching of the two frames' own keypoints. 'superpoint' is unavailable
    without its weights file; a file that exists but is not valid SuperPoint weights is an error.
    """
    methods: dict[str, Any] = {}
    budgets: dict[str, int] = {}
    for spec in config.methods:
        method, _, budget = spec.partition(":")
        if spec not in LEARNED_SPECS:
            if method not in classical.METHODS + (SUPERPOINT,):
                raise EvaluationError(f"config field 'methods': unknown method {spec!r} (known: learned, "
                                      f"{', '.join(classical.METHODS)}, {SUPERPOINT}, optionally 'name:budget')")
            budgets[method] = max(budgets.get(method, 0), int(budget) if budget else int(config.classical.max_keypoints))
    shared = {method: {"budget": b, "cache": {}} for method, b in budgets.items()}
    superpoint_detector = _superpoint_detector(config) if SUPERPOINT in budgets else None
    for spec in config.methods:
        if spec in LEARNED_SPECS:
            if not learned:
                raise EvaluationError(f"method '{spec}' needs trained parameters (a workdir with a checkpoint)")
            sparse = spec == "learned_sparse"
            for name, (params, model_config) in learned.items():
                methods[f"{name}_sparse" if sparse else name] = LearnedMethod(
                    params, learned_model_config(config, model_config),
                    dataclasses.replace(settings, matcher="sparse") if sparse else settings, int(config.batch_size))
            continue
        method = spec.partition(":")[0]
        args = (spec, settings, int(config.classical.max_keypoints), float(config.classical.ratio),
                int(config.batch_size), shared[method])
        if method == SUPERPOINT:
            if isinstance(superpoint_detector, str):
                methods[spec] = superpoint_detector
                continue
            shared[method]["detector"] = superpoint_detector
            methods[spec] = SuperPointMethod(*args)
            continue
        if not classical.available(method):
            methods[spec] = (f"not available in this OpenCV build (cv2 has no {method.upper()}_create, nor "
                             f"cv2.xfeatures2d; pip install opencv-contrib-python-headless has it)")
            continue
        methods[spec] = ClassicalMethod(*args)
    return methods, shared


def identity_estimates(num_frames: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The "no motion" answer for `num_frames` frames: (T_map_live = I (F, 4, 4), success (F,) True, inliers (F,) 0)."""
    return (np.tile(np.eye(4), (num_frames, 1, 1)), np.ones(num_frames, bool), np.zeros(num_frames, np.int64))
