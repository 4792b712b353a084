"""tcref.register and python -m tcref register: a user's arrays and files, any size, from any folder; bad
input ends in one line naming the argument."""

import cv2
import numpy as np
import pytest
import torch

import tcref
from tcref import __main__ as cli
from tcref import middlebury
from test_cli import one_line_error


@pytest.fixture(scope="module")
def half_pair():
    """The real Middlebury pair at half its size, as a user has it: uint8 RGB, depth in metres, K (3, 3)."""
    pair = middlebury.scaled(middlebury.as_tensors(middlebury.skimage_motorcycle()), 0.5)
    rgb = lambda x: np.rint(x[0].permute(1, 2, 0).numpy() * 255).astype(np.uint8)  # noqa: E731
    return {"rgb_r": rgb(pair["rgb_r"]), "depth_r": pair["depth_r"][0, 0].numpy(), "K_r": pair["K_r"][0].numpy(),
            "rgb_q": rgb(pair["rgb_q"]), "K_q": pair["K_q"][0].numpy(), "T_q_r": pair["T_q_r"][0].numpy()}


@pytest.mark.parametrize("method", ["sift_ours", "ours", "sift_pnp"])
def test_register_recovers_the_baseline(half_pair, method):
    p = half_pair
    result = tcref.register(p["rgb_r"], p["depth_r"], p["K_r"], p["rgb_q"], p["K_q"], method=method)
    assert isinstance(result, tcref.Registration) and result.T_q_r.shape == (4, 4)
    assert np.linalg.norm(result.T_q_r[:3, 3] - p["T_q_r"][:3, 3]) < 0.005  # of a 0.193 m baseline
    if method != "sift_pnp":
        assert result.sizes[-1] == (256, 368) and len(result.sizes) == 2  # 370x250 -> multiples of 16, 2 stages
        assert 0.8 < result.valid <= 1 and result.cost > 0


def test_register_refuses_what_does_not_fit(half_pair):
    p = half_pair
    args = [p["rgb_r"], p["depth_r"], p["K_r"], p["rgb_q"], p["K_q"]]
    cases = [(0, p["rgb_r"].astype(np.float32), "rgb_r"), (1, p["depth_r"][:100], "depth_r"),
             (1, np.zeros_like(p["depth_r"]), "depth_r"), (2, p["K_r"] * [[1, 1, 10], [1, 1, 1], [1, 1, 1]], "K_r"),
             (4, np.eye(4), "K_q"), (3, p["rgb_q"][:10], "rgb_q")]
    for index, value, name in cases:
        wrong = list(args)
        wrong[index] = value
        with pytest.raises(ValueError, match=name):
            tcref.register(*wrong, method="sift_pnp")
    with pytest.raises(ValueError, match="method"):
        tcref.register(*args, method="orb")


def write_pair(folder, p):
    cv2.imwrite(str(folder / "left.png"), cv2.cvtColor(p["rgb_r"], cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(folder / "right.jpg"), cv2.cvtColor(p["rgb_q"], cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95])
    cv2.imwrite(str(folder / "depth.png"), np.rint(p["depth_r"] * 5000).astype(np.uint16))  # TUM's scale
    np.save(folder / "depth.npy", p["depth_r"])
    return [f"{p['K_r'][0, 0]},{p['K_r'][1, 1]},{p['K_r'][0, 2]},{p['K_r'][1, 2]}",
            f"{p['K_q'][0, 0]},{p['K_q'][1, 1]},{p['K_q'][0, 2]},{p['K_q'][1, 2]}"]


def test_the_command_from_another_folder(tmp_path, monkeypatch, capsys, half_pair):
    K, K_query = write_pair(tmp_path, half_pair)
    monkeypatch.chdir(tmp_path)
    for depth in (["depth.png", "--depth-scale", "5000"], ["depth.npy"]):
        assert cli.main(["register", "left.png", depth[0], "right.jpg", "--K", K, "--K-query", K_query,
                         *depth[1:], "--out", "figure.png"]) == 0
        out = capsys.readouterr().out
        assert "T_q_r" in out and "368x256" in out and "confidence" in out and "wrote figure.png" in out
        x = float(out.split("translation [")[1].split()[0])
        assert abs(x + 0.193) < 0.005
    assert (tmp_path / "figure.png").stat().st_size > 10_000


def test_the_command_names_what_is_wrong(tmp_path, monkeypatch, capsys, half_pair):
    K, _ = write_pair(tmp_path, half_pair)
    monkeypatch.chdir(tmp_path)
    cv2.imwrite("gray8.png", half_pair["rgb_r"][..., 0])
    cv2.imwrite("small_depth.png", np.ones((20, 30), np.uint16))
    base = ["register", "left.png", "depth.png", "right.jpg", "--K", K]
    for argv, names in [
        (["register", "left.png", "missing.png", "right.jpg", "--K", K], ["missing.png"]),
        (["register", "nothing.png", "depth.png", "right.jpg", "--K", K], ["reference", "nothing.png"]),
        (["register", "left.png", "gray8.png", "right.jpg", "--K", K], ["depth", "gray8.png", "16-bit"]),
        (["register", "left.png", "small_depth.png", "right.jpg", "--K", K], ["small_depth.png", "30x20"]),
        (base[:-1] + ["1,2,3"], ["--K", "FX,FY,CX,CY"]),
        (base[:-1] + ["500,500,9000,100"], ["K_r", "principal point"]),
        (base + ["--depth-scale", "-1"], ["--depth-scale"]),
        (base + ["--threads", "0"], ["--threads"]),
        (base + ["--out", str(tmp_path)], ["--out"]),
    ]:
        assert cli.main(argv) == 2, argv
        one_line_error(capsys, *names)


def test_the_readme_register_example(tmp_path, monkeypatch, capsys):
    """The two commands of README.md's "Your own images", as a user pastes them, in an empty folder."""
    import shlex
    from pathlib import Path

    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    block = readme.split("## Your own images", 1)[1].split("```bash\n", 1)[1].split("```", 1)[0]
    write, register = block.replace("\\\n", " ").strip().splitlines()
    monkeypatch.chdir(tmp_path)
    assert write.startswith('python -c "') and "save_rgbd" in write
    exec(shlex.split(write)[2], {})
    argv = shlex.split(register)
    assert argv[:3] == ["python", "-m", "tcref"]
    assert cli.main(argv[3:]) == 0
    out = capsys.readouterr().out
    x = float(out.split("translation [")[1].split()[0])
    assert abs(x + 0.193) < 0.005 and (tmp_path / "register.png").is_file()
    K, K_query = middlebury.save_rgbd(middlebury.skimage_motorcycle(), tmp_path / "again")
    assert f"--K {K}" in register and f"--K-query {K_query}" in register
