"""The embedded default data: a procedural multi-experience stereo world, ray cast exactly.

- `route`: the taught centreline (closed-form heading, arc length).
- `scene`: ground bands, vertical structures, texture atlas, albedo (`build_world`).
- `textures`: periodic procedural tiles and trilinear sampling.
- `raycast`: ray–plane / box / cylinder intersection, screen-space culling, shadow caster grid.
- `lighting`, `sensor`: conditions of a time of day (sun, sky, headlight) and the camera response.
- `render`: `render_frame`, `render_stereo`, `render_depth`, `exact_disparity`.
- `trajectory`: one drive along the route (offsets, heading, speed).
- `generate`: the dataset writer (`generate_world`) and `world_from_metadata`.
- `report`: rendering checks of experiments.world_report (ground truth allowed): SGBM against the exact
  disparity, photometric consistency, the places compared (the feature checks are
  `selfsup_jax.evaluation.world_inliers`).
"""

from selfsup_jax.world.generate import (
    calibration,
    experience_conditions,
    experience_names,
    generate_world,
    make_drives,
    world_from_metadata,
)
from selfsup_jax.world.lighting import conditions_for_hour
from selfsup_jax.world.render import (
    cast,
    exact_disparity,
    render_depth,
    render_frame,
    render_stereo,
)
from selfsup_jax.world.scene import World, build_route, build_world
from selfsup_jax.world.trajectory import Drive, make_drive

__all__ = [
    "Drive", "World", "build_route", "build_world", "calibration", "cast", "conditions_for_hour",
    "exact_disparity", "experience_conditions", "experience_names", "generate_world", "make_drive",
    "make_drives", "render_depth", "render_frame", "render_stereo", "world_from_metadata",
]
