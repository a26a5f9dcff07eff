"""Feature-network benchmark: parameter counts, forward time per image, soft-matching cost and memory.

    python -m experiments.benchmarks.features [--configs tiny,cpu,paper] [--match-configs cpu,paper]
        [--repeats 3] [--json PATH]

(a) For each config: parameters of the encoder, the two decoders and in total; time of one jitted
    forward pass of one image (after a warm-up call; median over --repeats, the paper config runs
    once), against the encoder alone in the same run as the baseline. Wall time and process CPU
    time are both printed: on a shared machine the CPU time is the steadier figure.
(b) For each match config: one source/target pair of random block maps at the config's size and
    width, one keypoint per cell; value and gradient (w.r.t. the source descriptors and the target
    block maps) of `soft_match` (targets built chunk by chunk from the block maps) against the
    baseline `soft_assign` on the precomputed dense target descriptor map, both in this run: XLA's
    temporary-buffer size of each compiled program, and the time of the soft_match gradient (the
    paper size compiles both and times soft_match only; its dense baseline is reported as memory).
"""

import argparse
import json
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from experiments.benchmarks.common import benchmark_config
from selfsup_jax import features
from selfsup_jax.features import unet


def _time(fn, args, repeats):
    """Median wall and CPU seconds of fn(*args) after one warm-up call."""
    jax.block_until_ready(fn(*args))
    walls, cpus = [], []
    for _ in range(repeats):
        wall, cpu = time.perf_counter(), time.process_time()
        jax.block_until_ready(fn(*args))
        walls.append(time.perf_counter() - wall)
        cpus.append(time.process_time() - cpu)
    return statistics.median(walls), statistics.median(cpus)


def _count(tree) -> int:
    return sum(int(np.prod(x.shape)) for x in jax.tree.leaves(tree))


def forward(name: str, repeats: int) -> dict:
    model = benchmark_config(name).model
    net = features.feature_net_from_config(model)
    image = jax.random.uniform(jax.random.key(0), (1, model.image_height, model.image_width, 3))
    params = jax.jit(net.init)(jax.random.key(1), image)
    tree = params["params"]
    counts = {
        "encoder": _count(tree["encoder"]),
        "decoders": _count(tree["keypoint_decoder"]) + _count(tree["score_decoder"]),
        "total": _count(tree),
    }
    full = jax.jit(net.apply)
    encoder = jax.jit(lambda p, x: net.apply(p, x, method=features.FeatureNet.encode))
    net_wall, net_cpu = _time(full, (params, image), repeats)
    enc_wall, enc_cpu = _time(encoder, (params, image), repeats)
    result = dict(config=name, width=model.width, decoder_width=model.decoder_width,
                  image=[model.image_height, model.image_width], params=counts,
                  forward_wall_s=net_wall, forward_cpu_s=net_cpu,
                  encoder_wall_s=enc_wall, encoder_cpu_s=enc_cpu, repeats=repeats)
    print(f"[{name}] width {model.width:g} (decoders x{model.decoder_width:g}) at "
          f"{model.image_height}x{model.image_width}: params encoder {counts['encoder']:,} "
          f"decoders {counts['decoders']:,} total {counts['total']:,}")
    print(f"[{name}] forward per image: {net_wall * 1e3:.1f} ms wall, {net_cpu * 1e3:.1f} ms CPU; "
          f"encoder only (baseline): {enc_wall * 1e3:.1f} ms wall, {enc_cpu * 1e3:.1f} ms CPU; "
          f"ratio full/encoder {net_wall / enc_wall:.2f} (wall)")
    return result


def matching(name: str, repeats: int, time_baseline: bool) -> dict:
    model = benchmark_config(name).model
    height, width = model.image_height, model.image_width
    channels = unet.block_channels(model.width)[: unet.NUM_DESCRIPTOR_BLOCKS]
    keys = jax.random.split(jax.random.key(2), len(channels) + 1)
    maps = [jax.random.uniform(k, (height // 2**b, width // 2**b, c)) for b, (k, c) in enumerate(zip(keys, channels))]
    num_src = (height // model.cell_size) * (width // model.cell_size)
    src = features.normalize_descriptors(jax.random.normal(keys[-1], (num_src, sum(channels))))
    tau, chunk, stride = model.matching_temperature, model.match_chunk_size, model.match_stride

    def streamed(s, m):
        return jnp.sum(features.soft_assign_maps(s, m, tau, chunk, stride, model.descriptor_eps))

    def dense(s, m):
        desc, uv = features.dense_descriptors(m, stride, model.descriptor_eps)
        return jnp.sum(features.soft_assign(s, desc, uv, tau, chunk))

    result = dict(config=name, keypoints=num_src, target_points=(height // stride) * (width // stride),
                  channels=sum(channels), chunk_size=chunk, stride=stride)
    for label, fn in (("streamed", streamed), ("dense", dense)):
        grad = jax.jit(jax.grad(fn, argnums=(0, 1)))
        compiled = grad.lower(src, maps).compile()
        stats = compiled.memory_analysis()
        temp = getattr(stats, "temp_size_in_bytes", None) if stats is not None else None
        result[f"{label}_grad_temp_bytes"] = temp
        if label == "streamed" or time_baseline:
            wall, cpu = _time(compiled, (src, maps), repeats)
            result[f"{label}_grad_wall_s"], result[f"{label}_grad_cpu_s"] = wall, cpu
    parts = [f"[{name}] soft matching {num_src} keypoints x {result['target_points']} targets x "
             f"{sum(channels)} ch, value+gradient:"]
    for label in ("streamed", "dense"):
        temp = result[f"{label}_grad_temp_bytes"]
        text = f"{label}: temp {temp / 2**20:.0f} MiB" if temp is not None else f"{label}: temp n/a"
        if f"{label}_grad_wall_s" in result:
            text += f", {result[f'{label}_grad_wall_s'] * 1e3:.0f} ms wall, {result[f'{label}_grad_cpu_s'] * 1e3:.0f} ms CPU"
        parts.append(text)
    if result["streamed_grad_temp_bytes"] and result["dense_grad_temp_bytes"]:
        parts.append(f"memory ratio dense/streamed {result['dense_grad_temp_bytes'] / result['streamed_grad_temp_bytes']:.1f}")
    if "dense_grad_wall_s" in result:
        parts.append(f"time ratio dense/streamed {result['dense_grad_wall_s'] / result['streamed_grad_wall_s']:.2f} (wall)")
    print(" ".join(parts[:1]) + "\n  " + "; ".join(parts[1:]))
    return result


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--configs", default="tiny,cpu,paper", help="configs for (a), comma-separated")
    parser.add_argument("--match-configs", default="cpu,paper", help="configs for (b), comma-separated")
    parser.add_argument("--repeats", type=int, default=3, help="timed calls per figure (paper: 1)")
    parser.add_argument("--json", default=None, help="write the figures to this JSON file")
    args = parser.parse_args(argv)
    print(f"devices: {jax.devices()}")
    results = {"forward": [], "matching": []}
    for name in filter(None, args.configs.split(",")):
        results["forward"].append(forward(name, 1 if name == "paper" else args.repeats))
    for name in filter(None, args.match_configs.split(",")):
        paper = name == "paper"
        results["matching"].append(matching(name, 1 if paper else args.repeats, time_baseline=not paper))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)


if __name__ == "__main__":
    main()
