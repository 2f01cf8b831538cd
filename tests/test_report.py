"""torchhand.eval.report: the docs' tables come from the evaluation JSON, merged and summarised correctly."""
import json
import math

import pytest

from torchhand.eval.report import main, mean_ci, paired_difference, render, seed_runs


def _seeds_json(seeds, errors, success=0.5, fps=10.0, scale=1.1):
    runs = [{"mean_error_mm": e, "success_rate": success, "fps": fps} for e in errors]
    return {"scale": scale, "frames": [0, 200, 1], "method": "icp-pso", "finger_init": True, "seeds": seeds,
            "runs": runs, "mean_error_mm": sum(errors) / len(errors)}


def _write(d, name, obj):
    (d / name).write_text(json.dumps(obj))


def test_mean_ci_is_the_t_interval():
    m, sd, ci = mean_ci([10.0, 12.0, 14.0])
    assert m == 12.0 and sd == pytest.approx(2.0)
    # t(0.975, 2 dof) = 4.3027: the half-width is 4.3027 * 2 / sqrt(3)
    assert ci == pytest.approx(4.3027 * 2.0 / math.sqrt(3.0), abs=1e-4)
    one = mean_ci([7.0])
    assert one[0] == 7.0 and math.isnan(one[1]) and math.isnan(one[2])


def test_seed_parts_merge_by_seed_and_disagreement_is_an_error(tmp_path):
    _write(tmp_path, "seeds-paper.json", _seeds_json([0, 1], [20.0, 22.0]))
    _write(tmp_path, "seeds-paper-b.json", _seeds_json([2, 1], [24.0, 22.0]))  # seed 1 again, the same numbers
    s = seed_runs(tmp_path, "paper")
    assert s["seeds"] == [0, 1, 2] and s["error_mm"] == [20.0, 22.0, 24.0]
    _write(tmp_path, "seeds-paper-c.json", _seeds_json([1], [23.0]))
    with pytest.raises(ValueError, match="seed 1"):
        seed_runs(tmp_path, "paper")
    _write(tmp_path, "seeds-fast.json", _seeds_json([0], [30.0], scale=1.0))
    _write(tmp_path, "seeds-fast-b.json", _seeds_json([1], [31.0], scale=1.1))
    with pytest.raises(ValueError, match="differ"):
        seed_runs(tmp_path, "fast")


def test_blocks_are_rendered_in_place_and_the_rest_is_kept(tmp_path):
    _write(tmp_path, "seeds-paper.json", _seeds_json([0, 1, 2], [10.0, 12.0, 14.0], success=0.25))
    rows = {"icp-pso*": {"scale": 1.1, "mean_error_mm": 16.94, "ci95_mm": 1.4, "success_rate": 0.29},
            "icp-pso": {"scale": 1.1, "mean_error_mm": 32.2, "ci95_mm": 2.7, "success_rate": 0.17}}
    _write(tmp_path, "table2-s1.1.json", {"rows": rows})
    text = ("intro\n<!-- results:presets -->\nold\n<!-- /results -->\nmiddle\n"
            "<!-- results:table2-summary -->\n<!-- /results -->\nend\n")
    out = render(text, tmp_path)
    assert out.startswith("intro\n<!-- results:presets -->\n| preset |") and "old" not in out
    assert "\nmiddle\n" in out and out.endswith("<!-- /results -->\nend\n")
    # mean 12.0, t half-width 4.97, success 25%, three seeds
    assert "| `paper.yaml` |" in out and "| 12.0 ± 5.0 | 25.0% | 3 | – |" in out
    assert "| icp-pso* | 16.9 | 29.0% | 8.6 |" in out and "| icp-pso | 32.2 | 17.0% | 10.1 |" in out
    assert render(out, tmp_path) == out  # idempotent


def test_bad_blocks_and_missing_results_raise(tmp_path):
    with pytest.raises(ValueError, match="unknown table"):
        render("<!-- results:nope -->\n<!-- /results -->", tmp_path)
    with pytest.raises(ValueError, match="unbalanced"):
        render("<!-- results:presets -->\n", tmp_path)
    with pytest.raises(FileNotFoundError):
        render("<!-- results:table1 -->\n<!-- /results -->", tmp_path)


def test_check_mode_reports_stale_files(tmp_path, capsys):
    _write(tmp_path, "seeds-paper.json", _seeds_json([0, 1], [20.0, 22.0]))
    md = tmp_path / "r.md"
    md.write_text("<!-- results:seeds -->\n<!-- /results -->\n")
    assert main([str(md), "--results", str(tmp_path), "--check"]) == 1
    assert main([str(md), "--results", str(tmp_path)]) == 0
    assert main([str(md), "--results", str(tmp_path), "--check"]) == 0
    assert "20.00, 22.00" in md.read_text() and "--seeds 0,1 " in md.read_text()


def test_presets_take_the_speed_ratios_when_measured(tmp_path):
    _write(tmp_path, "seeds-paper.json", _seeds_json([0, 1], [20.0, 22.0]))
    _write(tmp_path, "seeds-fast.json", _seeds_json([0, 1], [25.0, 27.0]))
    _write(tmp_path, "presets-speed.json", {
        "rounds": 5, "threads": 1, "cpu": "x", "torch": "2.13.0", "load_average": [1.0, 2.0],
        "presets": {"paper": {"median_ms": 60.0, "ratio_to_paper": 1.0},
                    "fast": {"median_ms": 20.0, "ratio_to_paper": 0.336}}})
    out = render("<!-- results:presets -->\n<!-- /results -->\n<!-- results:speed -->\n<!-- /results -->\n",
                 tmp_path)
    assert "| 2 | 1.00× paper |" in out and "| 2 | 0.34× paper |" in out
    assert "| `fast.yaml` | 20.0 | 0.34 |" in out and "--rounds 5 --threads 1" in out


def test_table2_parts_of_one_scale_merge(tmp_path):
    row = lambda e: {"scale": 1.1, "mean_error_mm": e, "ci95_mm": 1.0, "success_rate": 0.2}
    _write(tmp_path, "table2-s1.1.json", {"rows": {"pso": row(40.0), "pso*": row(26.0), "icp": row(85.0),
                                                   "icp*": row(22.0), "icp-pso": row(32.0), "icp-pso*": row(17.0)}})
    _write(tmp_path, "table2-s1.1-forth.json", {"rows": {"forth": row(30.3), "forth*": row(19.6)}})
    out = render("<!-- results:table2 -->\n<!-- /results -->\n", tmp_path)
    assert "| forth | 30.3 ± 1.0 | 20.0% | 35.4 |" in out and "| icp-pso* | 17.0 ± 1.0 | 20.0% | 8.6 |" in out
    assert "table2 out/data_s1.1 --threads 1 --json docs/results/table2-s1.1.json" in out
    assert "--threads 1 --methods forth --json docs/results/table2-s1.1-forth.json" in out
    _write(tmp_path, "table2-s1.1-x.json", {"rows": {"forth": row(31.0)}})
    with pytest.raises(ValueError, match="row forth"):
        render("<!-- results:table2 -->\n<!-- /results -->\n", tmp_path)


def test_paired_difference_uses_common_seeds_only(tmp_path):
    _write(tmp_path, "seeds-paper.json", _seeds_json([0, 1, 2, 3], [20.0, 22.0, 24.0, 99.0]))
    _write(tmp_path, "seeds-fast.json", _seeds_json([0, 1, 2], [21.0, 24.0, 27.0]))
    d, ci, n = paired_difference(seed_runs(tmp_path, "paper"), seed_runs(tmp_path, "fast"))
    # differences 1, 2, 3: mean 2, sd 1, t(0.975, 2) = 4.3027
    assert n == 3 and d == pytest.approx(2.0) and ci == pytest.approx(4.3027 / math.sqrt(3.0), abs=1e-4)
    out = render("<!-- results:seeds -->\n<!-- /results -->\n", tmp_path)
    assert "| +2.00 (-0.48 to +4.48, 3 seeds) |" in out
