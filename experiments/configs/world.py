"""The embedded default world: a procedural route driven from dawn to night.

Generate it with

    python -m experiments.make_world --config=experiments/configs/world.py --out=/tmp/world_default

and a small one for tests with `--config=experiments/configs/world.py:tiny`. Any key can be
overridden on the command line, e.g. `--config.seed=3 --config.frames_per_experience=400`.
"""

import ml_collections

# Hours of the drives, in temporal order: denser around dawn and dusk, where the light changes fastest.
DEFAULT_HOURS = (5.0, 6.0, 7.0, 8.0, 10.0, 12.0, 14.0, 16.0, 18.0, 20.0, 21.0, 22.0)


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    c.name = "world"
    c.seed = 0
    c.hours = DEFAULT_HOURS               # one experience per hour, in this order
    c.frames_per_experience = 300         # frames per drive (same start and end pose)
    c.seasons = False                     # True: autumn colours, then snow, over the experiences
    c.workers = 2                         # render processes (the parent writes)

    c.route = ml_collections.ConfigDict()
    c.route.length = 300.0                # metres driven
    c.route.lead_in = 30.0                # straight road before the start (m)
    c.route.run_out = 80.0                # straight road after the end (m), seen from the last frames
    c.route.wavelengths = (260.0, 140.0, 75.0)  # heading sinusoids (m)
    c.route.max_curvature = 0.035         # bound on |curvature| (1/m): radius ≥ ~29 m

    c.scene = ml_collections.ConfigDict()
    c.scene.tile_size = 256               # texture tile side (texels, power of two)
    c.scene.road_half_width = 2.2         # asphalt band (m either side of the centreline)
    c.scene.shoulder_width = 1.0          # gravel band beyond the asphalt (m)
    c.scene.clearance = 3.3               # no structure closer to the centreline (m)
    c.scene.near_spacing = 4.5            # mean spacing of structures per side (m)
    c.scene.far_spacing = 22.0            # mean spacing of distant buildings per side (m)
    c.scene.far_lateral = 60.0            # distant buildings lie 0.5–1 × this from the route (m)
    c.scene.structure_mix = ml_collections.ConfigDict(
        {"wall": 0.18, "building": 0.17, "container": 0.12, "hedge": 0.13, "pole": 0.15, "tree": 0.25})

    c.camera = ml_collections.ConfigDict()
    c.camera.width = 256
    c.camera.height = 128
    c.camera.focal_ratio = 0.5            # fu = fv = ratio · width: 90° horizontal field of view
    c.camera.baseline = 0.24              # m
    c.camera.mount_height = 1.5           # m above the ground
    c.camera.pitch_down_deg = 15.0

    c.trajectory = ml_collections.ConfigDict()
    c.trajectory.max_lateral_offset = 0.5           # m
    c.trajectory.offset_wavelengths = (110.0, 60.0, 35.0)  # m
    c.trajectory.max_extra_yaw_deg = 1.5            # on top of the offset's slope
    c.trajectory.yaw_wavelengths = (50.0, 23.0)     # m
    c.trajectory.speed_variation = 0.2              # speed within 0.8–1.2 × the mean
    c.trajectory.speed_wavelengths = (260.0, 110.0, 45.0)  # m
    c.trajectory.end_ramp = 12.0                    # offsets and yaw fade to zero at both ends (m)
    c.trajectory.frame_interval = 1.0               # s between frames

    c.lighting = ml_collections.ConfigDict()
    c.lighting.latitude_deg = 43.8        # Toronto
    c.lighting.declination_deg = 20.0     # mid summer (the In-the-Dark data: summer 2016)
    c.lighting.solar_noon_hour = 13.3     # local daylight time of the highest sun
    c.lighting.sun_irradiance = 1.0
    c.lighting.sky_irradiance = 0.32
    c.lighting.twilight_scale_deg = 2.2   # sky light falls by e per this many degrees below the horizon
    c.lighting.night_sky_irradiance = 1.0e-4
    c.lighting.headlight_intensity = 0.15  # irradiance at 1 m on the beam axis
    c.lighting.headlight_position = (0.3, 0.0, 0.7)  # vehicle frame (m)
    c.lighting.headlight_pitch_deg = 8.0
    c.lighting.headlight_inner_deg = 14.0
    c.lighting.headlight_outer_deg = 32.0

    c.sensor = ml_collections.ConfigDict()
    c.sensor.target = 0.2                 # metered linear level
    c.sensor.reference_albedo = 0.25
    c.sensor.max_exposure_time = 8.0      # relative to the exposure at gain 1 that suits ~noon
    c.sensor.max_gain = 12.0
    c.sensor.read_noise = 0.0012          # σ at gain 1, linear units
    c.sensor.full_well = 6000.0           # shot noise: variance = signal · gain / full_well
    c.sensor.white_balance_strength = 0.5

    if arg == "tiny":
        c.name = "world_tiny"
        c.hours = (6.0, 12.0, 19.0, 22.0)
        c.frames_per_experience = 30
        c.route.length = 30.0
        c.route.run_out = 40.0
        c.trajectory.end_ramp = 5.0
        c.trajectory.offset_wavelengths = (40.0, 25.0)
        c.trajectory.speed_wavelengths = (30.0, 15.0)
        c.camera.width = 128
        c.camera.height = 64
        c.scene.tile_size = 128
        c.workers = 1
    elif arg not in (None, ""):
        raise ValueError(f"unknown world config variant {arg!r} (known: tiny)")
    return c
