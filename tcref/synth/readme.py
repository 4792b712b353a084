"""The dataset's README.md, filled in with the manifest's numbers (written by ``tcref.synth.writer``)."""

from tcref.synth.conditions import CONDITIONS

def _plural(count, noun):
    return f"{count} {noun}" + ("" if count == 1 else "s")


def _depth_row(name, stats):
    return (f"| {name} | {stats['valid_fraction']:.2f} | {100 * stats['median_relative_error']:.1f}% "
            f"| {stats['fraction_within_5_percent']:.2f} |")


def render(manifest):
    """README.md text for a dataset described by ``manifest`` (dict)."""
    stats = manifest["statistics"]
    width, height = manifest["image_size"]
    scale = manifest.get("scale", 1)  # absent in manifests written before make-data --scale
    options = f" --scale {scale}" if scale != 1 else ""
    splits = manifest.get("splits", list(manifest["towns"]))  # absent in manifests written before make-data --only
    if len(splits) == 1:
        options += f" --only {splits[0]}"
    K = manifest["camera"]["K"]
    towns, sampling = manifest["towns"], manifest["sampling"]
    sequences = manifest["sequences"]
    lines_sequences = "\n".join(f"| `{s['name']}` | {s['split']} | {s['condition']} | {s['frames']} |"
                                for s in sequences)
    train, test = towns["train"], towns["test"]
    only_line = (f"- Made with `--only {splits[0]}`: the frames of the {splits[0]} town alone; the other "
                 "town's traversals are not rendered.\n" if len(splits) == 1 else "")
    conditions = "\n".join(f"- **{c.name}**: {c.description}" for c in CONDITIONS.values())
    depth = stats["sgm_depth"]
    depth_rows = "\n".join(_depth_row(name, depth[name]) for name in ["all"] + [c for c in CONDITIONS if c in depth])

    def triplet_line(key):
        t = stats[key]
        if not t["count"]:
            return f"- `{key}`: none"
        return (f"- `{key}`: {t['count']} triplets; baseline r0-q median {t['baseline_m']['median']:.2f} m, "
                f"max {t['baseline_m']['max']:.2f} m; angle median {t['angle_deg']['median']:.2f}°, max "
                f"{t['angle_deg']['max']:.2f}°; r0-r1 distance median {t['r0_r1_distance_m']['median']:.1f} m; "
                f"{100 * t['across_conditions']:.0f}% of them across conditions")

    return f"""# data_small: the bundled dataset of tcref

A tiny street-scene relocalization dataset rendered by `tcref/synth/` (numpy + OpenCV), the
way the paper rendered CARLA: the same route driven several times under different times of
day and weather, with cars and pedestrians that differ between drives, depth from
semi-global matching on a rendered stereo pair, semantic labels and exact camera poses.

Rebuild it, byte for byte on the same machine and library versions, in a few minutes on two
cores (`--force` replaces the dataset but keeps `models/`, the trained checkpoints):

    python -m tcref make-data --seed {manifest['seed']}{options} --out data_small --force

Read it with `tcref.data`: `load_manifest`, `load_frame`, `load_poses`, `load_triplets`,
`load_pairs`, `TripletDataset`, `PairDataset`. The ground truth between traversals
(`T_q_r0`, `T_q_r1`, `T_q_r`) is there for evaluation only: training by transform
consistency uses `T_r0_r1`, the relative pose within one traversal.

## Contents

- {stats['frames']} frames ({width}×{height} px) in {len(sequences)} traversals of two towns:
  **train**, town seed {train['seed']}, a {train['route_length_m']:.0f} m route with
  {_plural(train['bends'], 'bend')} and a frame every ~{train['frame_spacing_m']:g} m; **test**, town seed
  {test['seed']}, a different town, a {test['route_length_m']:.0f} m route with
  {_plural(test['bends'], 'bend')} and a frame every ~{test['frame_spacing_m']:g} m.
{only_line}{triplet_line('train_triplets')}
{triplet_line('test_triplets')}
- `test_pairs`: {stats['test_pairs']['count']} pairs (r0, q) of the test triplets, for the benchmark.

| sequence | split | condition | frames |
|---|---|---|---|
{lines_sequences}

## Conditions

{conditions}

Between conditions the light's direction, intensity and colour temperature change, so raw
intensities of one place differ (day against night most of all), while the geometry does not.

## Files

    manifest.json            the index (below)
    train_triplets.txt       "sequence r0 r1 sequence_q q" per line: r0, r1 frames of one traversal,
    test_triplets.txt        q a frame of another traversal of the same town
    test_pairs.txt           "sequence_r r sequence_q q" per line
    <split>_<NN>_<condition>/
        rgb/000000.png         8-bit RGB (sRGB-like tone curve)
        depth/000000.png       16-bit SGM depth in millimetres, 0 = invalid
        depth_true/000000.png  16-bit rendered depth in millimetres, 0 = sky or beyond 65.535 m
        labels/000000.png      8-bit Cityscapes label ids
        poses.txt              one T_w_c per line: 16 numbers, row-major
        intrinsics.txt         K (3 lines of 3 numbers), the same for every frame

Lines starting with `#` in the triplet and pair files are comments. `manifest.json` holds
`image_size` [W, H] (`scale` times 160×96: {scale} here, `make-data --scale`),
`sequences` (name, condition, split, frames), the `triplets` and `pairs` file names, the `seed`,
the `towns`, the `camera`, the `labels`, the `sampling` limits and the `statistics` quoted here.

## Conventions

- Camera frame as in OpenCV: x right, y down, z forward. World frame: x east, y north, **z up**,
  the road at z = 0.
- `T_w_c` maps camera points to the world, `p_w = T_w_c @ p_c`; `T_ab` maps frame b to frame a,
  so `T_q_r0 = inv(T_w_q) @ T_w_r0` and `T_r0_r1 = inv(T_w_r0) @ T_w_r1`.
- `K` = [[{K[0][0]:g}, 0, {K[0][2]:g}], [0, {K[1][1]:g}, {K[1][2]:g}], [0, 0, 1]] at {width}×{height}:
  pixel centres at integer coordinates, (x, y) order. Halving it follows
  `tcref.camera.scale_intrinsics`: f/2, (c + 0.5)/2 - 0.5 (a 4-level pyramid {width}×{height} ... {width // 8}×{height // 8}).
- Depth is along the optical axis (z), in metres once loaded; 0 means invalid, never NaN.
- Labels (Cityscapes ids): road marking 6, road 7, sidewalk 8, building 11, pole 17,
  vegetation 21, sky 23, person 24, car 26. Cityscapes has no road-marking class; 6 is the id
  CARLA uses for `RoadLine`. Street lamps, bollards and their arms are poles; tree trunks are
  vegetation. Every class occurs.

## How it was made

- **World** (`tcref/synth/world.py`, `road.py`): a street of straight segments with bends
  (junctions with zebra crossings and stop lines), two driving lanes with dashed centre and
  solid edge lines, parking strips, kerbs, paved sidewalks; buildings on both sides, their
  facades textured procedurally (bricks, plaster or concrete; windows with frames; shop fronts
  with doors and signs, `textures.py`); trees, bushes, lamps every 24 m, bollards.
- **Traffic** (`traffic.py`): parked cars, oncoming cars, cars ahead in our lane, pedestrians on
  both sidewalks, drawn anew for every traversal and moving during it.
- **Traversals** (`rig.py`): the route is driven with a lateral offset and a camera yaw relative
  to the road that vary slowly and differ between traversals, plus small pitch, roll and
  height changes; a stereo rig {manifest['camera']['height_m']:g} m above the road, baseline
  {manifest['camera']['baseline_m']:g} m, the left camera being the frame's.
- **Rendering** (`shapes.py`, `shading.py`, `render.py`): ray casting against the ground plane,
  boxes, cylinders and ellipsoids gives exact depth and labels; textures are looked up from world
  coordinates (mip-mapped facades), lit by sky light, sun with cast shadows, lamps, headlights,
  fog; exposure, a glow around lights and a tone curve. Images are rendered at
  {manifest['camera']['supersample']}× the resolution and averaged (anti-aliasing). Depth and labels
  are those of the ray through each output pixel's centre.
- **Depth** (`stereo.py`): Gaussian sensor noise is added to both rendered views (8-bit),
  `cv2.StereoSGBM` (3-way, block {manifest['camera']['sgm_block_size']}, {manifest['camera']['sgm_num_disparities']}
  disparities) matches them at {manifest['camera']['supersample']}× the resolution; depths beyond
  {manifest['camera']['sgm_max_depth_m']:g} m are dropped, and each output pixel takes the lower median of its
  2×2 block only where all four are valid and agree within 5%. The stored RGB is the left view
  (noise included) averaged to {width}×{height}.
- **Triplets** (`pairs.py`): r1 is 1 or 2 frames from r0 in the same traversal; q is drawn from
  the frames of the other traversals within {sampling['max_distance_m']:g} m and {sampling['max_angle_deg']:g}° of r0,
  with weight exp(-baseline / {sampling['baseline_scale_m']:g} m).

## Measured statistics

SGM depth against the rendered depth, over the pixels that have a true depth (valid: SGM gives a
depth; median over the valid pixels; within 5%: the fraction of all those pixels whose SGM depth
is valid and within 5%):

| condition | valid | median error | within 5% |
|---|---|---|---|
{depth_rows}
"""
