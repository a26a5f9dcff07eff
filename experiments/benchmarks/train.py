"""Training-step and inference benchmark against the machine's measured matmul peak.

    python -m experiments.benchmarks.train [--configs tiny,cpu,paper] [--repeats 5] [--json PATH]

Baseline, measured first in the same run: a jitted float32 matmul (--matmul-size square, median of
--repeats), giving the machine's practical peak in GFLOP/s.

Per config, on synthetic pairs of the config's image size (random texture; the target is the source
shifted by a few pixels, constant disparity, so RANSAC and the loss see realistic valid data):
  train step  compile time; median wall time of the jitted EM step (network on both images, soft
              assignment, RANSAC, M-step gradient, Adam) over --repeats (--paper-repeats for paper,
              at --paper-batch pairs); pairs/s.
  inference   median wall time per image of the jitted feature extractor
              (`localization.extract_features`: network, keypoints, descriptors and scores at them).
  FLOPs       XLA's cost analysis of the compiled programs. XLA counts a loop body once, so the
              training figure is estimated as 3 x (network forward FLOPs of both images, from the
              loop-free inference program's network part) + 4 x the soft assignment's forward FLOPs
              (computed analytically: logits N*M*2C, softmax-weighted coordinates N*M*4, the target
              descriptors rebuilt per chunk M*C*8; x4 = forward, rematerialised forward, backward);
              the XLA figure of the step is printed as well (a lower bound).
  fraction    achieved GFLOP/s (FLOPs / time) divided by the matmul peak.
On a shared machine the figures move with the load; process CPU time is printed next to wall time.
"""

import argparse
import json
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from experiments.benchmarks.common import benchmark_config
from selfsup_jax.extractor.inference import extract_features
from selfsup_jax.training import losses, parallel
from selfsup_jax.training import step as step_lib
from selfsup_jax.training.data import make_batch
from selfsup_jax.training.state import create_state


def _time(fn, repeats):
    """Median wall and CPU seconds of fn() (already warm)."""
    walls, cpus = [], []
    for _ in range(repeats):
        wall, cpu = time.perf_counter(), time.process_time()
        jax.block_until_ready(fn())
        walls.append(time.perf_counter() - wall)
        cpus.append(time.process_time() - cpu)
    return statistics.median(walls), statistics.median(cpus)


def _flops(compiled) -> float:
    cost = compiled.cost_analysis()
    if isinstance(cost, (list, tuple)):
        cost = cost[0]
    return float(cost.get("flops", float("nan"))) if cost else float("nan")


def matmul_peak(size: int, repeats: int) -> dict:
    a = jax.random.normal(jax.random.key(0), (size, size), jnp.float32)
    b = jax.random.normal(jax.random.key(1), (size, size), jnp.float32)
    mm = jax.jit(jnp.matmul)
    jax.block_until_ready(mm(a, b))
    wall, cpu = _time(lambda: mm(a, b), repeats)
    gflops = 2 * size**3 / wall / 1e9
    print(f"[baseline] float32 matmul {size}x{size}: {wall * 1e3:.1f} ms wall, {cpu * 1e3:.1f} ms CPU, "
          f"{gflops:.1f} GFLOP/s")
    return {"size": size, "wall_s": wall, "cpu_s": cpu, "gflops": gflops}


def synthetic_batch(rng: np.random.Generator, batch: int, height: int, width: int, calibration) -> step_lib.Batch:
    """Random-texture pairs: target = source shifted by 4 px, constant 8 px disparity."""
    import cv2

    images = []
    for _ in range(batch):
        noise = rng.normal(size=(height, width + 4, 3)).astype(np.float32)
        texture = cv2.GaussianBlur(noise, (0, 0), 1.5)
        texture = np.clip(128 + 60 * texture / texture.std(), 0, 255).astype(np.uint8)
        images.append((texture[:, :width], texture[:, 4:]))
    disparity = np.full((batch, height, width), 8.0, np.float32)
    intrinsics = np.tile([calibration["fu"], calibration["fv"], calibration["cu"], calibration["cv"], 0.24],
                         (batch, 1))
    return make_batch(np.stack([s for s, _ in images]), np.stack([t for _, t in images]), disparity,
                      disparity, intrinsics)


def soft_assign_forward_flops(config) -> float:
    """Analytic forward FLOPs of one pair's soft assignment (see the module docstring)."""
    from selfsup_jax.features import unet

    m = config.model
    n = (m.image_height // m.cell_size) * (m.image_width // m.cell_size)
    targets = (m.image_height // m.match_stride) * (m.image_width // m.match_stride)
    channels = unet.descriptor_dim(m.width, m.get("descriptor_head", 0))
    return float(n * targets * (2 * channels + 4) + targets * channels * 8)


def bench(name: str, repeats: int, batch_size: int | None, peak_gflops: float) -> dict:
    config = benchmark_config(name)
    if batch_size:
        config.train.batch_size = batch_size
    batch_size = int(config.train.batch_size)
    m = config.model
    height, width = int(m.image_height), int(m.image_width)
    mesh = parallel.make_mesh(1)
    state, model, tx = create_state(config, jax.random.key(0))
    settings = losses.settings_from_config(config)
    calibration = {"fu": 0.5 * width, "fv": 0.5 * width, "cu": (width - 1) / 2, "cv": (height - 1) / 2}
    batch = parallel.shard_batch(synthetic_batch(np.random.default_rng(0), batch_size, height, width,
                                                 calibration), mesh)
    state = parallel.replicate(state, mesh)
    key = jax.random.key(1)
    fn = step_lib.make_train_step(model, tx, settings, mesh)
    t = time.perf_counter()
    compiled = fn.lower(state, batch, key).compile()
    compile_s = time.perf_counter() - t
    step_flops_xla = _flops(compiled)
    holder = {"state": state}

    def run():
        holder["state"], metrics = compiled(holder["state"], batch, key)
        return metrics

    jax.block_until_ready(run())
    step_wall, step_cpu = _time(run, repeats)

    params = holder["state"].params
    image = batch.source_image[0]
    extractor = jax.jit(lambda p, x: extract_features(p, x, m))
    extract_compiled = extractor.lower(params, image).compile()
    extract_flops = _flops(extract_compiled)
    jax.block_until_ready(extract_compiled(params, image))
    inf_wall, inf_cpu = _time(lambda: extract_compiled(params, image), repeats)

    soft = soft_assign_forward_flops(config)
    train_flops = batch_size * (3 * 2 * extract_flops + 4 * soft)
    result = dict(
        config=name, image=[height, width], width=m.width, decoder_width=m.decoder_width,
        batch_size=batch_size, repeats=repeats, compile_s=compile_s,
        step_wall_s=step_wall, step_cpu_s=step_cpu, pairs_per_s=batch_size / step_wall,
        train_flops_per_step_estimate=train_flops, train_step_flops_xla_lower_bound=step_flops_xla,
        train_gflops=train_flops / step_wall / 1e9,
        train_fraction_of_peak=train_flops / step_wall / 1e9 / peak_gflops,
        inference_wall_s=inf_wall, inference_cpu_s=inf_cpu, inference_flops=extract_flops,
        inference_gflops=extract_flops / inf_wall / 1e9,
        inference_fraction_of_peak=extract_flops / inf_wall / 1e9 / peak_gflops,
        soft_assign_forward_flops_per_pair=soft,
    )
    print(f"[{name}] {height}x{width} width {m.width:g} batch {batch_size}: compile {compile_s:.1f} s; "
          f"train step {step_wall * 1e3:.0f} ms wall ({step_cpu * 1e3:.0f} ms CPU), "
          f"{result['pairs_per_s']:.2f} pairs/s; ~{train_flops / 1e9:.2f} GFLOP/step "
          f"(XLA lower bound {step_flops_xla / 1e9:.2f}) = {result['train_gflops']:.1f} GFLOP/s, "
          f"{100 * result['train_fraction_of_peak']:.0f}% of the matmul peak")
    print(f"[{name}] inference {inf_wall * 1e3:.1f} ms/image wall ({inf_cpu * 1e3:.1f} ms CPU), "
          f"{extract_flops / 1e9:.3f} GFLOP/image = {result['inference_gflops']:.1f} GFLOP/s, "
          f"{100 * result['inference_fraction_of_peak']:.0f}% of the matmul peak")
    return result


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--configs", default="tiny,cpu,paper", help="comma-separated config names")
    parser.add_argument("--repeats", type=int, default=5, help="timed calls per figure")
    parser.add_argument("--paper-repeats", type=int, default=1, help="timed calls for the paper config")
    parser.add_argument("--paper-batch", type=int, default=1, help="pairs per step for the paper config")
    parser.add_argument("--matmul-size", type=int, default=2048, help="side of the baseline matmul")
    parser.add_argument("--json", default=None, help="write the figures to this JSON file")
    args = parser.parse_args(argv)
    print(f"devices: {jax.devices()}")
    peak = matmul_peak(args.matmul_size, args.repeats)
    results = {"matmul_peak": peak, "configs": []}
    for name in filter(None, args.configs.split(",")):
        paper = name == "paper"
        try:
            results["configs"].append(bench(name, args.paper_repeats if paper else args.repeats,
                                            args.paper_batch if paper else None, peak["gflops"]))
        except (MemoryError, RuntimeError) as e:  # XLA reports allocation failures as RuntimeError
            print(f"[{name}] could not run on this machine: {type(e).__name__}: {e}")
            results["configs"].append({"config": name, "error": f"{type(e).__name__}: {e}"})
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)


if __name__ == "__main__":
    main()
