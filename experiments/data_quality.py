"""Stage 1's data-quality figures of a dataset, without running stage 1: per experience the textured
share of its frames (`selfsup_jax.place_recognition.quality`) against the pairs config's thresholds,
and, given a finished stage-1 output, the share of VO steps that fell back.

    python -m experiments.data_quality --data=runs/default/world [--pairs=runs/default/pairs] [--json=F]

Reads only; prints one line per experience and the lowest frame of all.
"""

import dataclasses
import json
import pathlib

import numpy as np
from absl import app, flags
from ml_collections import config_flags

from selfsup_jax import cli
from selfsup_jax.data import load_dataset
from selfsup_jax.place_recognition import quality

_CONFIG = config_flags.DEFINE_config_file("config", "experiments/configs/pairs.py", "Stage-1 configuration.",
                                          lock_config=True)
_DATA = flags.DEFINE_string("data", None, "Dataset folder (any format `load_dataset` reads).", required=True)
_PAIRS = flags.DEFINE_string("pairs", "", "Optional build_pairs output: VO fallbacks from its report.json.")
_JSON = flags.DEFINE_string("json", "", "Optional file for the figures as JSON.")


def main(argv):
    del argv
    with cli.user_errors():
        settings = quality.QualitySettings.from_config(_CONFIG.value.get("quality"))
        dataset = load_dataset(_DATA.value)
        vo = {}
        if _PAIRS.value:
            vo = json.loads((pathlib.Path(_PAIRS.value) / "report.json").read_text()).get("vo", {})
        figures, lowest = {}, (np.inf, "", -1)
        for e in dataset:
            shares = quality.frame_texture(e, settings)
            usable, reason = quality.texture_verdict(shares, settings)
            entry = {"frames": len(e), "usable_frames": int(usable.sum()), **quality.summary(shares),
                     "lowest_frame": int(np.argmin(shares)), "left_out_for_texture": reason}
            if "fallbacks" in vo.get(e.name, {}):
                entry["vo_fallback_share"] = vo[e.name]["fallbacks"] / max(len(e) - 1, 1)
            figures[e.name] = entry
            if shares.min() < lowest[0]:
                lowest = (float(shares.min()), e.name, int(np.argmin(shares)))
            print(f"{e.name}: textured share min {entry['textured_share_min']:.3f} (frame {entry['lowest_frame']}) "
                  f"p5 {entry['textured_share_p5']:.3f} median {entry['textured_share_median']:.3f}; "
                  f"usable {entry['usable_frames']}/{len(e)}"
                  + (f"; VO fallbacks {entry['vo_fallback_share']:.1%}" if "vo_fallback_share" in entry else ""),
                  flush=True)
        print(f"lowest frame: {lowest[1]} {lowest[2]}, textured share {lowest[0]:.3f} = "
              f"{lowest[0] / settings.min_textured_share:.1f} x the threshold {settings.min_textured_share:g} "
              f"(block {settings.block_size} px, gradient >= {settings.min_gradient:g} grey levels)")
        if vo:
            worst = max((f.get("vo_fallback_share", 0.0), n) for n, f in figures.items())
            print(f"most VO fallbacks: {worst[1]} {worst[0]:.1%} (threshold {settings.max_vo_fallback_share:.0%})")
        if _JSON.value:
            record = {"settings": dataclasses.asdict(settings), "experiences": figures}
            pathlib.Path(_JSON.value).write_text(json.dumps(record, indent=2) + "\n")


if __name__ == "__main__":
    app.run(main)
