"""Dataset readers (NYU, ICVL, MSRA-2015, HANDS 2017): our own renders written in each format and read back.

Units, axes and joint order are checked by projecting the ground-truth fingertips onto the depth they came
with: a tip joint sits at the end of its finger, so where the tip is visible the surface at its pixel is at
most a finger radius (< 10 mm at scale 1.1) plus 1 mm of PNG quantisation away from the joint's z.  Tips that
another finger hides, or whose pixel falls just past the silhouette, fail that test on correct data too
(a fifth to a quarter of them on these four poses), so a reader passes when at least 70 % of the tips land;
a flipped axis or another frame's joints land 0-20 % (checked below, so the test can tell them apart).
"""
import json

import numpy as np
import pytest
import torch

from torchhand.cli import main
from torchhand.data import DatasetError, open_dataset
from torchhand.data.hands17 import HANDS17_CAMERA, HANDS17_JOINT_MAP, write_hands17
from torchhand.data.icvl import ICVL_JOINT_MAP, write_icvl
from torchhand.data.msra15 import MSRA15_CAMERA, read_msra15_bin, write_msra15, write_msra15_bin
from torchhand.data.nyu import NYU_CAMERA, NYU_JOINT_MAP, write_nyu
from torchhand.data.sequence import expand_joints
from torchhand.eval.tracking import scale_from_joints
from torchhand.model.layout import JOINT_NAMES, TIP_JOINTS

SCALE = 1.1
FRAMES = [0, 60, 120, 180]
TIP_NAMES = [JOINT_NAMES[j] for j in TIP_JOINTS]


@pytest.fixture(scope="module")
def synthetic():
    """Mesh renders (no noise) of four subject-1 poses at scale 1.1 in the three cameras, and their joints."""
    from torchhand.model.hand import HandModel
    from torchhand.synth.motion import subject1_motion
    from torchhand.synth.noise import NoiseConfig
    from torchhand.synth.scene import SceneConfig, render_scene

    poses = torch.as_tensor(subject1_motion())[FRAMES]
    with torch.no_grad():
        joints = HandModel(scale=SCALE).joints(poses).double().numpy()
    cfg = SceneConfig(noise=NoiseConfig(enabled=False))
    depth = {}
    for name, cam in (("msra", MSRA15_CAMERA), ("nyu", NYU_CAMERA), ("hands17", HANDS17_CAMERA)):
        depth[name] = np.stack([render_scene(p, scale=SCALE, camera=cam, config=cfg, seed=0).depth for p in poses])
    return joints, depth


def _fill(expanded, joints, fill_with):
    """NaN rows of a dataset layout filled with one of our joints (the fixture has no value for them)."""
    out = expanded.copy()
    nan = np.isnan(out[0, :, 0])
    for k in np.flatnonzero(nan):
        out[:, k] = joints[:, JOINT_NAMES.index(fill_with.get(int(k), "wrist"))]
    return out


@pytest.fixture(scope="module")
def written(synthetic, tmp_path_factory):
    """Each format written to a temporary folder: {dataset: (path, written depth)}."""
    joints, depth = synthetic
    root = tmp_path_factory.mktemp("datasets")
    nyu36 = _fill(expand_joints(joints, NYU_JOINT_MAP, 36), joints, {})
    write_nyu(root / "nyu", depth["nyu"], nyu36)
    icvl16 = _fill(expand_joints(joints, ICVL_JOINT_MAP, 16), joints, {1: "thumb_pip", 2: "thumb_dip"})
    write_icvl(root / "icvl", depth["msra"], icvl16)
    write_msra15(root / "msra15" / "P0" / "1", depth["msra"], joints)
    write_hands17(root / "hands17", depth["hands17"], expand_joints(joints, HANDS17_JOINT_MAP, 21))
    return {"nyu": (root / "nyu", depth["nyu"]), "icvl": (root / "icvl", depth["msra"]),
            "msra15": (root / "msra15" / "P0" / "1", depth["msra"]),
            "hands17": (root / "hands17", depth["hands17"])}


def _tips_on_surface(seq, joints=None, tol_mm=15.0) -> float:
    """Fraction of (frame, fingertip) pairs whose pixel has depth within ``tol_mm`` of the tip's z."""
    joints = seq.joints if joints is None else joints
    c = seq.camera
    hits = []
    for i in range(len(seq)):
        d = seq.depth(i)
        for n in TIP_NAMES:
            x, y, z = joints[i, seq.joint_names.index(n)]
            u, v = int(round(c["fx"] * x / z + c["cx"])), int(round(c["fy"] * y / z + c["cy"]))
            inside = 0 <= u < c["width"] and 0 <= v < c["height"]
            hits.append(inside and d[v, u] > 0 and abs(d[v, u] - z) < tol_mm)
    return float(np.mean(hits))


EXPECTED_SHARED = {
    "nyu": JOINT_NAMES,
    "msra15": JOINT_NAMES,
    "hands17": JOINT_NAMES,
    "icvl": tuple(n for n in JOINT_NAMES if n.endswith("_tip") or (n.endswith(("_mcp", "_pip"))
                                                                    and not n.startswith("thumb"))),
}


@pytest.mark.parametrize("name", ["nyu", "icvl", "msra15", "hands17"])
def test_round_trip_units_axes_and_joint_order(name, written, synthetic):
    joints, _ = synthetic
    path, depth = written[name]
    seq = open_dataset(name, path)
    assert len(seq) == len(FRAMES) and seq.joint_names == EXPECTED_SHARED[name]
    # the shared joints come back as written, in our order (text formats: 1e-3 mm of rounding)
    assert np.abs(seq.joints - joints[:, list(seq.joint_indices)]).max() < 1e-3
    for i in range(len(seq)):
        d = seq.depth(i)
        assert d.dtype == np.float32 and d.shape == (seq.camera["height"], seq.camera["width"])
        # integer formats store whole mm (exact after rounding), MSRA-2015 float32 (exact)
        want = depth[i].astype(np.float32) if name == "msra15" else np.rint(depth[i]).astype(np.float32)
        assert np.array_equal(d, want)
    assert _tips_on_surface(seq) >= 0.7
    # the same check refuses a flipped axis and a wrong joint order
    for flip in ([1.0, -1.0, 1.0], [-1.0, 1.0, 1.0]):
        assert _tips_on_surface(seq, seq.joints * np.array(flip)) < 0.4
    shuffled = seq.joints[[1, 2, 3, 0]]  # each frame labelled with another frame's joints
    assert _tips_on_surface(seq, shuffled) < 0.4


@pytest.mark.parametrize("name", ["nyu", "icvl", "msra15", "hands17"])
def test_scale_from_the_palm(name, written):
    """The renders are of the model at scale 1.1: the palm-size estimate gives it back."""
    assert scale_from_joints(open_dataset(name, written[name][0])) == pytest.approx(SCALE, rel=1e-4)


def test_nyu_file_axes_and_eval14(written):
    """joint_data.mat holds y up, as the published files do; eval14 keeps the joints of the 14 standard ones."""
    import scipy.io

    path = written["nyu"][0]
    seq = open_dataset("nyu", path)
    mat = scipy.io.loadmat(path / "joint_data.mat")
    tip = mat["joint_xyz"][0, 0, 18]  # F4_KNU3_A, the index tip
    assert np.allclose(tip * [1, -1, 1], seq.joints[0, seq.joint_names.index("index_tip")])
    uvd = mat["joint_uvd"][0, 0, 18]
    assert uvd[1] == pytest.approx(NYU_CAMERA["fy"] * -tip[1] / tip[2] + NYU_CAMERA["cy"])
    e14 = open_dataset("nyu", path, joints="eval14")
    assert set(e14.joint_names) == {"wrist", *TIP_NAMES, "index_pip", "middle_pip", "ring_pip", "little_pip",
                                    "thumb_pip", "thumb_dip"}


def test_msra15_bin_layout(tmp_path):
    """Header of six int32 (image size, crop), then the crop's float32 row by row."""
    d = np.zeros((240, 320), np.float32)
    d[10:13, 20:24] = np.arange(12, dtype=np.float32).reshape(3, 4) + 300.5
    p = tmp_path / "000000_depth.bin"
    write_msra15_bin(p, d)
    raw = p.read_bytes()
    assert list(np.frombuffer(raw[:24], "<i4")) == [320, 240, 20, 10, 24, 13]
    assert np.array_equal(np.frombuffer(raw[24:], "<f4"), np.arange(12) + 300.5)
    assert np.array_equal(read_msra15_bin(p), d)
    write_msra15_bin(p, np.zeros((240, 320)))  # no depth at all: an empty crop
    assert len(p.read_bytes()) == 24 and not read_msra15_bin(p).any()


def test_bad_input_names_the_file(written, tmp_path):
    # truncated .bin
    src = written["msra15"][0]
    bad = tmp_path / "P0" / "1"
    bad.mkdir(parents=True)
    for f in src.iterdir():
        (bad / f.name).write_bytes(f.read_bytes())
    b = bad / "000001_depth.bin"
    b.write_bytes(b.read_bytes()[:-8])
    seq = open_dataset("msra15", tmp_path, subject="P0", gesture="1")
    with pytest.raises(DatasetError, match=r"000001_depth\.bin.*truncated"):
        seq.depth(1)
    b.write_bytes(b.read_bytes()[:10])
    with pytest.raises(DatasetError, match="header"):
        seq.depth(1)
    # a crop outside the image
    hdr = np.array([320, 240, 300, 0, 330, 1], "<i4").tobytes() + np.zeros(30, "<f4").tobytes()
    b.write_bytes(hdr)
    with pytest.raises(DatasetError, match="not inside"):
        seq.depth(1)
    # missing frame and missing joint file
    b.unlink()
    with pytest.raises(DatasetError, match=r"000001_depth\.bin.*missing"):
        open_dataset("msra15", bad)
    with pytest.raises(DatasetError, match="give the subject"):
        open_dataset("msra15", tmp_path)
    # NYU: a missing depth image, a 16-bit image where RGB is expected, a truncated .mat
    nyu = tmp_path / "nyu"
    nyu.mkdir()
    for f in written["nyu"][0].iterdir():
        (nyu / f.name).write_bytes(f.read_bytes())
    (nyu / "depth_1_0000004.png").unlink()
    with pytest.raises(DatasetError, match=r"depth_1_0000004\.png: depth image"):
        open_dataset("nyu", nyu)
    (nyu / "depth_1_0000004.png").write_bytes((written["icvl"][0] / "Depth" / "seq" / "image_0000.png").read_bytes())
    with pytest.raises(DatasetError, match=r"depth_1_0000004\.png: expected an 8-bit RGB"):
        open_dataset("nyu", nyu).depth(3)
    m = nyu / "joint_data.mat"
    m.write_bytes(m.read_bytes()[:300])
    with pytest.raises(DatasetError, match=r"joint_data\.mat"):
        open_dataset("nyu", nyu)
    with pytest.raises(DatasetError, match="not found"):
        open_dataset("nyu", tmp_path / "empty")
    # ICVL: a label line with a value missing or NaN, an empty label file, a missing image
    icvl = tmp_path / "icvl"
    icvl.mkdir()
    lines = (written["icvl"][0] / "labels.txt").read_text().splitlines()
    (icvl / "labels.txt").write_text(lines[0].rsplit(" ", 1)[0] + "\n")
    with pytest.raises(DatasetError, match=r"labels\.txt: line 1 has 48 fields"):
        open_dataset("icvl", icvl)
    (icvl / "labels.txt").write_text(lines[0].rsplit(" ", 1)[0] + " nan\n")
    with pytest.raises(DatasetError, match="NaN"):
        open_dataset("icvl", icvl)
    (icvl / "labels.txt").write_text("\n")
    with pytest.raises(DatasetError, match="no frames"):
        open_dataset("icvl", icvl)
    (icvl / "labels.txt").write_text(lines[0] + "\n")
    with pytest.raises(DatasetError, match=r"image_0000\.png: depth image"):
        open_dataset("icvl", icvl)
    (tmp_path / "empty_icvl").mkdir()
    with pytest.raises(DatasetError, match="no label file"):
        open_dataset("icvl", tmp_path / "empty_icvl")
    # HANDS 2017: a missing annotation file, a wrong-size image
    with pytest.raises(DatasetError, match=r"Training_Annotation\.txt: annotation file not found"):
        open_dataset("hands17", icvl)
    h = tmp_path / "hands17"
    (h / "images").mkdir(parents=True)
    (h / "Training_Annotation.txt").write_text((written["hands17"][0] / "Training_Annotation.txt").read_text())
    for i in range(len(FRAMES)):
        (h / "images" / f"image_D{i + 1:08d}.png").write_bytes(
            (written["icvl"][0] / "Depth" / "seq" / "image_0000.png").read_bytes())
    with pytest.raises(DatasetError, match=r"image_D00000001\.png: depth is 320x240, the camera 640x480"):
        open_dataset("hands17", h).depth(0)
    with pytest.raises(ValueError, match="unknown dataset"):
        open_dataset("nyu2", h)


@pytest.fixture(scope="module")
def tiny_config(tmp_path_factory):
    import yaml

    p = tmp_path_factory.mktemp("cfg") / "tiny.yaml"
    p.write_text(yaml.safe_dump({"optim": {"particles": 8, "generations": 2, "compile": False}}))
    return p


def test_eval_from_ground_truth(written, tiny_config, tmp_path, capsys):
    """msra15 shares all 21 joints: the first frame starts from the IK pose of its ground truth."""
    out = tmp_path / "r.json"
    rc = main(["eval", "msra15", str(written["msra15"][0]), "--frames", "0:1", "--config", str(tiny_config),
               "--json", str(out)])
    assert rc == 0
    r = json.loads(out.read_text())
    assert r["metric_joints"] == ["wrist"] + TIP_NAMES and len(r["per_joint_error_mm"]) == 21
    assert r["init"].startswith("ground truth") and r["scale"] == pytest.approx(SCALE, rel=1e-4)
    assert r["per_frame_error_mm"][0] < 10.0  # started at the truth (noise-free render at the model's scale)
    assert r["mean_error_mm"] == pytest.approx(np.mean(r["per_frame_error_mm"]))
    # the metric is the mean of its joints' errors
    assert r["mean_error_mm"] == pytest.approx(np.mean([r["per_joint_error_mm"][n] for n in r["metric_joints"]]))
    text = capsys.readouterr().out
    assert "metric over 6 joints (wrist, index_tip" in text and "per joint (mm): wrist" in text


def test_eval_without_a_wrist_tracks_from_scratch(written, tiny_config, tmp_path, capsys):
    """ICVL has no wrist (and no thumb base) for the IK: tracking starts from finger detection, the metric
    is over the five tips, and the output says both."""
    out = tmp_path / "r.json"
    rc = main(["eval", "icvl", str(written["icvl"][0]), "--frames", "0:1", "--config", str(tiny_config),
               "--json", str(out)])
    assert rc == 0
    r = json.loads(out.read_text())
    assert r["metric_joints"] == TIP_NAMES and len(r["per_joint_error_mm"]) == 13
    assert "from scratch" in r["init"] and "lacks 8 of our joints" in r["init"]
    assert r["mean_error_mm"] == pytest.approx(np.mean([r["per_joint_error_mm"][n] for n in r["metric_joints"]]))
    assert "from scratch" in capsys.readouterr().out
    assert main(["eval", "icvl", str(tmp_path / "missing"), "--config", str(tiny_config)]) == 2
