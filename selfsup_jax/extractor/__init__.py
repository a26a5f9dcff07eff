"""The trained network as a feature extractor (the inference API), and its `jax.export` artifact.

- `inference`: `extract_features(params, image, config) -> Features` (pure, jittable, vmap-able),
  `extract_dense_features` (plus the descriptor block maps for dense matching), `make_extractor`
  (jitted, size-checked), `build_model`.
- `export`: `export_extractor(params, config, path)` (a standard `jax.export` file with a symbolic
  batch, lowered for the CPU and CUDA, plus plain weights and a JSON) and `load_exported(path)`.

Nothing is imported here, so that `from selfsup_jax.extractor.export import load_exported` runs an
exported artifact without importing the model code (`selfsup_jax.features`, Flax).
"""
