"""tcref.tum: quaternions against scipy, the association, a round trip of the bundled test town through
the TUM layout (frames, poses, triplets, pairs and the benchmark's results the same), the error lines."""

import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from tcref import data, tum
from tcref.__main__ import main as cli
from tcref.evaluate import run_benchmark
from tcref.synth import pairs

ROOT = Path(__file__).resolve().parent.parent / "data_small"
STREET = ["--max-distance", str(pairs.MAX_DISTANCE), "--max-angle", str(pairs.MAX_ANGLE), "--baseline-scale",
          str(pairs.BASELINE_SCALE), "--frame-spacing", "0", "--frame-angle", "0"]  # the bundled data's sampling
METHODS = ["identity", "sift_pnp", "intensity"]


def test_quaternions_match_scipy_both_ways():
    rotations = Rotation.random(200, random_state=0)
    R = rotations.as_matrix()
    assert np.allclose(tum.quaternion_to_matrix(rotations.as_quat()), R, atol=1e-12)  # scipy: (x, y, z, w)
    for k in range(len(R)):
        q = tum.matrix_to_quaternion(R[k])
        assert q[3] >= 0 and np.allclose(np.abs(q @ rotations[k].as_quat()), 1, atol=1e-12)  # q or -q
    for angle in (0.0, 1e-8, np.pi - 1e-7, np.pi):  # near identity and near a half turn
        for axis in np.eye(3):
            R_edge = Rotation.from_rotvec(angle * axis).as_matrix()
            assert np.allclose(tum.quaternion_to_matrix(tum.matrix_to_quaternion(R_edge)), R_edge, atol=1e-12)


def test_association_is_one_to_one_closest_first_within_the_tolerance():
    rgb = np.array([0.0, 0.033, 0.066, 0.5])
    depth = np.array([0.030, 0.040, 0.072, 0.9])
    assert tum.associate(rgb, depth, 0.02) == [(1, 0), (2, 2)]
    assert tum.associate(rgb, depth, 0.035) == [(1, 0), (2, 2)]  # 0.030 goes to 0.033 (closer than to 0.0)
    assert tum.associate(rgb, depth, 0.045) == [(0, 1), (1, 0), (2, 2)]  # 0.0 takes the one left, 0.040


@pytest.fixture(scope="module")
def round_trip(tmp_path_factory):
    """data_small's test town exported (depth in mm, at 1000 units per m: lossless) and imported back."""
    folder = tmp_path_factory.mktemp("tum")
    assert cli(["tum", "export", str(ROOT), "--split", "test", "--depth-scale", "1000",
                "--out", str(folder / "tum")]) == 0
    sequences = sorted(str(p) for p in (folder / "tum").iterdir())
    assert cli(["tum", "import", "--test", *sequences, "--K", "90,90,79.5,47.5", "--depth-scale", "1000", *STREET,
                "--out", str(folder / "back")]) == 0
    return folder


def test_round_trip_keeps_frames_poses_intrinsics_triplets_and_pairs(round_trip):
    back = round_trip / "back"
    names = [s["name"] for s in data.load_manifest(ROOT)["sequences"] if s["split"] == "test"]
    imported = [s["name"] for s in data.load_manifest(back)["sequences"]]
    assert imported == [f"{n[:8]}{n}" for n in names]  # test_NN_ + the TUM folder's name
    rename = dict(zip(names, imported))
    for name in names[:3]:
        for k in (0, 7, 19):
            a, b = data.load_frame(ROOT, name, k), data.load_frame(back, rename[name], k)
            assert (a.rgb == b.rgb).all() and (a.depth == b.depth).all() and (b.depth_true == b.depth).all()
            assert (b.labels == 0).all() and (a.K == b.K).all()
        assert np.allclose(data.load_poses(ROOT, name), data.load_poses(back, rename[name]), rtol=0, atol=1e-6)
    for kind, load in (("triplets", data.load_triplets), ("pairs", data.load_pairs)):
        original = [tuple(rename.get(v, v) for v in row) for row in load(ROOT, "test")]
        assert load(back, "test") == original and len(original) == 240


def test_depth_at_tum_factor_5000_is_within_its_quantisation_and_zero_beyond_13_m(round_trip, tmp_path):
    sequence = round_trip / "tum" / "test_00_sunny"
    assert cli(["tum", "import", "--test", str(sequence), "--K", "fr1", "--depth-scale", "1000", *STREET,
                "--max-distance", "20", "--min-time-gap", "0.3", "--out", str(tmp_path / "one")]) == 0
    metres = data.load_frame(round_trip / "back", "test_00_test_00_sunny", 3).depth[0].numpy()
    tum.export_dataset(round_trip / "back", tmp_path / "tum5000", depth_scale=5000, split="test")
    stamp = f"{3 * tum.EXPORT_PERIOD + tum.EXPORT_DEPTH_DELAY:.6f}"
    stored = cv2.imread(str(tmp_path / "tum5000" / "test_00_test_00_sunny" / "depth" / f"{stamp}.png"), -1) / 5000
    near = (metres > 0) & (metres < 65535 / 5000)
    assert near.mean() > 0.3 and np.abs(stored[near] - metres[near]).max() <= 0.5 / 5000 + 1e-6
    assert (stored[~near] == 0).all()
    one = data.load_manifest(tmp_path / "one")  # one sequence: q from the same one, >= 0.3 s (3 frames) from r0
    assert one["camera"]["K"][0] == [517.3, 0, 318.6]
    triplets = data.load_triplets(tmp_path / "one", "test")
    assert triplets and all(s == q and abs(r0 - iq) >= 3 for s, r0, _, q, iq in triplets)


def test_the_benchmark_gives_the_same_results_through_both_readers(round_trip):
    """Frames and pairs are identical, so every number is: compared exactly, all but the dataset's name."""
    a, b = (run_benchmark(root, {}, METHODS, max_pairs=24, max_triplets=8, progress=False)
            for root in (ROOT, round_trip / "back"))
    assert a["methods"] == b["methods"] and a["failures"] == b["failures"]
    for table, key in (("per_pair", "t_m"), ("per_pair", "r_deg"), ("per_triplet", "relative_pose_error_m")):
        assert a[table][key] == b[table][key]
    assert 0 < a["methods"]["sift_pnp"]["success@0.25"] < 1  # not a trivial agreement


def _broken(round_trip, tmp_path, change):
    """A copy of an exported sequence with ``change(folder)`` applied, imported: the error line."""
    folder = tmp_path / "seq"
    shutil.copytree(round_trip / "tum" / "test_00_sunny", folder)
    change(folder)
    return folder


def _replace_line(path, number, text):
    lines = path.read_text().splitlines()
    lines[number - 1] = text
    path.write_text("\n".join(lines) + "\n")


def _shift_depth_stamps(folder):
    path = folder / "depth.txt"
    path.write_text("".join(f"{float(t) + 100:.6f} {f}\n" for t, f in (line.split() for line in
                                                                         path.read_text().splitlines()[2:])))


@pytest.mark.parametrize("change, args, message", [
    (lambda f: (f / "rgb.txt").unlink(), [], "rgb.txt: no such file"),
    (lambda f: _replace_line(f / "groundtruth.txt", 5, "0.2 1 2 3 0 0 0"), [],
     "groundtruth.txt, line 5: expected 'timestamp tx ty tz qx qy qz qw' (8 fields), got '0.2 1 2 3 0 0 0'"),
    (lambda f: _replace_line(f / "groundtruth.txt", 3, "0.000000 1 2 3 0 0 0 2"), [],
     "groundtruth.txt: expected unit quaternions qx qy qz qw, the one at timestamp 0.000000 has norm 2.0000"),
    (_shift_depth_stamps, [], "no rgb.txt timestamp (0.000-1.900 s) has a depth.txt (100.005-101.905 s) and a "
                              "groundtruth.txt (0.000-1.900 s) timestamp within 0.02 s"),
    (lambda f: cv2.imwrite(str(f / "depth" / "0.505000.png"), np.zeros((48, 80), np.uint16)), [],
     "0.505000.png: expected 160x96 pixels like the first colour image, got 80x48"),
    (lambda f: cv2.imwrite(str(f / "depth" / "0.505000.png"), np.zeros((96, 160), np.uint8)), [],
     "0.505000.png: expected a 16-bit one-channel depth image, got a 1-channel uint8 image"),
    (lambda f: cv2.imwrite(str(f / "rgb" / "0.000000.png"), np.zeros((90, 160, 3), np.uint8)), [],
     "0.000000.png: expected W and H multiples of 16, at least 32 (the network's four-level pyramid), "
     "got 160x90"),
    (lambda f: (f / "rgb" / "0.100000.png").unlink(), [], "0.100000.png: no such file"),
    (lambda f: None, ["--K", "90,90,79.5"], "--K: expected fx,fy,cx,cy (4 numbers, pixels) or one of fr1, fr2, fr3, "
                                            "ros, got '90,90,79.5'"),
    (lambda f: None, ["--min-time-gap", "0"], "--min-time-gap: expected a positive number, got 0.0"),
])
def test_bad_input_ends_in_one_line_naming_the_file_or_option(round_trip, tmp_path, capsys, change, args, message):
    folder = _broken(round_trip, tmp_path, change)
    assert cli(["tum", "import", "--test", str(folder), "--K", "90,90,79.5,47.5", "--out", str(tmp_path / "out"),
                *args]) == 2
    error = capsys.readouterr().err
    assert message in error and error.count("\n") == 1, error
    assert not (tmp_path / "out").exists() and [p.name for p in tmp_path.iterdir()] == ["seq"]  # nothing left behind


def test_import_refuses_a_full_output_folder_and_no_sequences(round_trip, tmp_path, capsys):
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "notes.txt").write_text("a user's file")
    sequence = str(round_trip / "tum" / "test_00_sunny")
    assert cli(["tum", "import", "--test", sequence, "--K", "fr1", "--out", str(tmp_path / "out")]) == 2
    assert "--out" in capsys.readouterr().err and (tmp_path / "out" / "notes.txt").exists()
    assert cli(["tum", "import", "--K", "fr1", "--out", str(tmp_path / "new")]) == 2
    assert "--train / --test: expected at least one TUM sequence folder" in capsys.readouterr().err


def test_help_imports_no_torch():
    probe = ("import sys\nfrom tcref import __main__\ntry:\n    __main__.main(['tum', 'import', '--help'])\n"
             "except SystemExit:\n    pass\nprint('torch' in sys.modules, file=sys.stderr)")
    result = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True)
    assert result.stderr.strip() == "False" and "--min-time-gap" in result.stdout
