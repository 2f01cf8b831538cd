import json

import numpy as np
import pytest
import torch
import yaml

from torchhand.cli import main
from torchhand.data import open_subject
from torchhand.eval.metrics import joint_error, summarize
from torchhand.eval.perturb import LEVELS, perturb_to_level


def test_metric_and_summary():
    truth = torch.zeros(2, 21, 3)
    est = truth.clone()
    est[0, [0, 4, 8, 12, 16, 20], 0] = 6.0  # every evaluation joint 6 mm off
    est[1, 1:4, 0] = 100.0  # non-evaluation joints do not count
    assert torch.allclose(joint_error(est, truth), torch.tensor([6.0, 0.0]))
    s = summarize([5.0, 15.0, 9.9, 10.0])
    assert s["mean_error_mm"] == pytest.approx(9.975) and s["success_rate"] == 0.5 and s["ci95_mm"] > 0


def test_perturbations_hit_their_levels(model, motion):
    g = torch.Generator().manual_seed(0)
    truth = model.joints(motion[:1])
    for lo, hi in LEVELS:
        p = perturb_to_level(model, motion[0], lo, hi, 20, g)
        e = joint_error(model.joints(p), truth)
        assert torch.all((e >= lo) & (e <= hi)) and e.std() > 1.0  # spread over the band, not one value


@pytest.fixture(scope="module")
def synth_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("syn")
    assert main(["synth", "msra14", str(d), "--frames", "0:3", "--seed", "1"]) == 0
    return d


@pytest.fixture(scope="module")
def tiny_config(tmp_path_factory):
    p = tmp_path_factory.mktemp("cfg") / "tiny.yaml"
    p.write_text(yaml.safe_dump({"optim": {"particles": 8, "generations": 3}}))
    return p


def test_synth_writes_a_readable_subject(synth_dir):
    sub = open_subject(synth_dir, "Subject1")
    assert len(sub) == 3 and sub.scale == 1.1
    d = sub.depth(0)
    assert d.shape == (240, 320) and 2000 < (d > 0).sum() < 40000
    # ground-truth joints project onto the rendered hand region
    j = sub.joints[0]
    u = np.round(241.42 * j[:, 0] / j[:, 2] + 160).astype(int)
    v = np.round(241.42 * j[:, 1] / j[:, 2] + 120).astype(int)
    assert (d[v, u] > 0).mean() > 0.7


def test_eval_single_frame_json(synth_dir, tmp_path):
    out = tmp_path / "t1.json"
    rc = main(["eval", "single-frame", str(synth_dir), "--frames", "0:1", "--methods", "pso,icp-pso-k4",
               "--generations", "3", "--inits", "1", "--no-compile", "--json", str(out), "--plots", str(tmp_path)])
    assert rc == 0
    r = json.loads(out.read_text())["results"]
    for m in ("pso", "icp-pso-k4"):
        for lv in ("15-25", "25-35", "35-45"):
            assert 0 <= r[m][lv]["success_rate"] <= 1 and r[m][lv]["mean_error_mm"] > 0
            assert "ci95_mm" in r[m][lv]
    assert (tmp_path / "fig5_convergence.png").stat().st_size > 1000


def test_eval_msra14_json(synth_dir, tmp_path, tiny_config):
    out = tmp_path / "t2.json"
    rc = main(["eval", "msra14", str(synth_dir), "--subject", "Subject1", "--config", str(tiny_config),
               "--json", str(out), "--plot", str(tmp_path / "e.png")])
    assert rc == 0
    r = json.loads(out.read_text())
    assert len(r["per_frame_error_mm"]) == 3 and 0 <= r["success_rate"] <= 1 and r["fps"] > 0
    assert r["per_frame_error_mm"][0] < 10.0  # the first frame starts from the ground truth
    assert r["mean_error_mm"] == pytest.approx(np.mean(r["per_frame_error_mm"]))


def test_eval_msra14_seeds_average_runs(synth_dir, tmp_path, tiny_config, capsys):
    """--seeds runs once per seed: per-seed means, their average, the per-frame average of the runs."""
    out = tmp_path / "seeds.json"
    rc = main(["eval", "msra14", str(synth_dir), "--config", str(tiny_config), "--seeds", "3,4", "--json", str(out)])
    assert rc == 0
    r = json.loads(out.read_text())
    assert r["seeds"] == [3, 4] and len(r["runs"]) == 2
    assert [x["mean_error_mm"] for x in r["runs"]] == r["seed_mean_error_mm"]
    assert r["mean_error_mm"] == pytest.approx(np.mean(r["seed_mean_error_mm"]))
    per_run = np.array([x["per_frame_error_mm"] for x in r["runs"]])
    assert np.allclose(r["per_frame_error_mm"], per_run.mean(0))
    assert r["seed_sd_mm"] == pytest.approx(np.std(r["seed_mean_error_mm"], ddof=1))
    assert main(["eval", "msra14", str(synth_dir), "--config", str(tiny_config), "--seeds", "1,x"]) == 2
    assert "comma-separated integers" in capsys.readouterr().err


def test_eval_msra14_one_frame_protocol(synth_dir, tmp_path, tiny_config, capsys):
    """--protocol one-frame: every frame from the previous frame's truth and from its own; no memory, so a
    second run gives the same numbers (a tracking run would not be comparable frame by frame)."""
    from torchhand.eval.tracking import run_one_frame
    from torchhand.tracker import TrackerConfig

    out = tmp_path / "one.json"
    rc = main(["eval", "msra14", str(synth_dir), "--config", str(tiny_config), "--protocol", "one-frame",
               "--json", str(out)])
    assert rc == 0
    r = json.loads(out.read_text())
    assert r["protocol"] == "one-frame" and len(r["per_frame_error_mm"]) == len(r["per_frame_floor_mm"]) == 2
    assert r["mean_error_mm"] == pytest.approx(np.mean(r["per_frame_error_mm"]))
    assert r["floor_error_mm"] == pytest.approx(np.mean(r["per_frame_floor_mm"]))
    # started at the truth, even the tiny optimizer stays near it (the first tracked frame's bound above)
    assert max(r["per_frame_floor_mm"]) < 10.0
    again = run_one_frame(synth_dir, config=TrackerConfig.load(tiny_config), progress=False)
    assert again["per_frame_error_mm"] == r["per_frame_error_mm"]
    assert main(["eval", "msra14", str(synth_dir), "--protocol", "one-frame", "--seeds", "1,2"]) == 2
    assert "no memory" in capsys.readouterr().err


def test_track_real_sr305_frames(tmp_path, tiny_config):
    """Real sensor frames (Intel SR305, 640x480, 0.125 mm units): no crash, one line per frame."""
    from pathlib import Path

    data = Path(__file__).parent / "data" / "sr305"
    out = tmp_path / "poses.jsonl"
    rc = main(["track", str(data), "--camera", "sr305", "--depth-unit", "0.124987", "--out", str(out),
               "--config", str(tiny_config), "--overlay", str(tmp_path / "ov")])
    assert rc == 0
    lines = [json.loads(l) for l in out.read_text().splitlines()]
    assert len(lines) == 2 and all(l["status"] in ("tracking", "reinitialized", "lost", "empty") for l in lines)
    assert all(len(l["pose"]) == 26 and len(l["joints"]) == 21 for l in lines)
    assert len(list((tmp_path / "ov").glob("*.png"))) == 2


def test_cli_errors_are_clear(tmp_path, capsys):
    assert main(["eval", "msra14", str(tmp_path / "missing")]) == 2
    assert "error" in capsys.readouterr().err


def test_synth_sphere_renderer_puts_points_on_the_model(tmp_path):
    """`synth --renderer spheres` renders the cost's own model: at the ground-truth pose every sampled
    point lies on a sphere surface up to the median filter's smoothing at the silhouette (RMS < 1 mm),
    while the LibHand mesh render of the same pose, forearm cut off, leaves millimetres of misfit."""
    from torchhand import Camera, Cost, HandModel, observe
    from torchhand.tracker import wrist_cut_plane
    from torchhand.data.msra14 import open_subject
    from torchhand.synth.motion import subject1_motion

    assert main(["synth", "msra14", str(tmp_path / "s"), "--frames", "0:1", "--renderer", "spheres"]) == 0
    assert main(["synth", "msra14", str(tmp_path / "m"), "--frames", "0:1", "--no-noise"]) == 0
    model = HandModel(scale=1.1)
    theta = torch.as_tensor(subject1_motion())[:1].float()
    rms = {}
    for kind in ("s", "m"):
        obs = observe(open_subject(tmp_path / kind, "Subject1").depth(0), Camera.msra(),
                      generator=torch.Generator().manual_seed(0), cut=wrist_cut_plane(model, theta[0], 15))
        cost = Cost(model, obs)
        p = cost.residual_terms(theta)[0] / cost.sqrt_w[0]
        rms[kind] = float(p.pow(2).mean().sqrt())
    assert rms["s"] < 1.0 and rms["m"] > 2 * rms["s"], rms


def test_bench_passes_its_options_through(capsys):
    """`torchhand bench --opt` reaches torchhand/bench.py's own parser (argparse's REMAINDER
    alone rejected a leading option): an unknown option is reported by the benchmark's usage line."""
    with pytest.raises(SystemExit) as e:
        main(["bench", "--no-such-option"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "--quick" in err and "--no-such-option" in err
