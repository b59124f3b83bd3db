"""benchmarks/bench_geometry.py without training: run keys (resumability) and the acceptance lines."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

import bench_geometry as bench  # noqa: E402


def _runs(tmp_path: Path, **overrides):
    cfg = bench.GeometryBenchConfig(out=tmp_path, **{"iterations": 90, **overrides})
    maps = {"oracle": tmp_path / "capture" / "mvsa_oracle_x", "planesweep": tmp_path / "capture" / "mvsa_planesweep"}
    return {(r.label, r.source): r for r in bench._train_runs(cfg, "room", tmp_path, tmp_path / "capture", maps)}


def test_runs_are_keyed_by_their_flags_and_typed_as_a_user_would(tmp_path):
    base = _runs(tmp_path)
    tuned = _runs(tmp_path, mvsa_args="--pipeline.model.opacity.weight 0.1")
    assert tuned["splatfacto", "-"].folder == base["splatfacto", "-"].folder  # plain does not read --mvsa-args
    for source in ("oracle", "planesweep"):
        assert tuned["mvsa-splatfacto", source].folder != base["mvsa-splatfacto", source].folder
        assert "--pipeline.model.opacity.weight" in tuned["mvsa-splatfacto", source].command
    assert base["mvsa-splatfacto", "oracle"].folder != base["mvsa-splatfacto", "planesweep"].folder
    assert _runs(tmp_path, iterations=91)["splatfacto", "-"].folder != base["splatfacto", "-"].folder
    # moving the work folder keeps the keys (paths are not part of them)
    moved = _runs(tmp_path / "elsewhere")
    assert all(moved[k].folder.name == base[k].folder.name for k in base)
    plain = " ".join(base["splatfacto", "-"].command)
    assert "--pipeline.model.regularise False --pipeline.datamanager.seed sparse" in plain
    assert "--max-num-iterations 90 --pipeline.model.resolution-schedule 30 --pipeline.model.warmup-length 45" in plain
    mvsa = base["mvsa-splatfacto", "oracle"].command
    assert mvsa[mvsa.index("--pipeline.datamanager.mvsa-dir") + 1].endswith("mvsa_oracle_x")
    assert mvsa[-5:] == ("nerfstudio-data", "--eval-mode", "interval", "--eval-interval", "8")  # the subcommand comes last


def _rows(mvsa: dict, fusion: dict, plain: dict):
    metrics = {"f1": 0.4, "f2": 0.6, "chamfer": 0.05, "accuracy": 0.02, "precision2": 0.8, "recall2": 0.5,
               "normal_consistency": 0.9, "psnr": 25.0, "train_s": 10.0}
    return [{"scene": "room", "source": "-", "run": "splatfacto", **metrics, **plain},
            {"scene": "room", "source": "oracle", "run": "mvsa-splatfacto", **metrics, **mvsa},
            {"scene": "room", "source": "oracle", "run": "fusion", **metrics, "psnr": None, **fusion}]


def test_acceptance_names_the_failing_scene_and_its_numbers():
    verdicts = {r["criterion"]: r for r in bench.acceptance(_rows(
        mvsa={"f1": 0.5, "f2": 0.7, "precision2": 0.55, "psnr": 24.4},
        fusion={"f1": 0.45, "f2": 0.65},
        plain={"f1": 0.2, "f2": 0.4, "chamfer": 0.1, "accuracy": 0.05}))}
    assert verdicts["mvsa F >= fusion F (1 % and 2 %)"]["passed"]
    assert verdicts["mvsa F >= 2 x plain F (1 % and 2 %)"]["failing"] == {"room/oracle": "F 0.500/0.700 vs plain 0.200/0.400"}
    assert verdicts["mvsa chamfer and accuracy < plain"]["passed"]
    assert verdicts["mvsa precision@2% >= 0.6"]["failing"] == {"room/oracle": "0.550"}
    assert verdicts["mvsa PSNR >= plain PSNR - 0.5 dB"]["failing"] == {"room/oracle": "24.40 vs 25.00"}
    lines = bench.format_acceptance(list(verdicts.values())).splitlines()
    assert lines[0].startswith("PASS") and lines[1].startswith("FAIL") and "room/oracle" in lines[1]


def test_a_missing_mesh_fails_only_the_criteria_that_read_it():
    rows = _rows(mvsa={"f1": 0.9, "f2": 0.95}, fusion={}, plain={"f1": 0.1, "f2": 0.2, "chamfer": 0.1, "accuracy": 0.05})
    rows[2].update(bench.table_row("room", "oracle", "fusion", None))  # the fusion produced no mesh
    verdicts = {r["criterion"]: r for r in bench.acceptance(rows)}
    assert verdicts["mvsa F >= fusion F (1 % and 2 %)"]["failing"] == {"room/oracle": "no value: fusion"}
    assert all(v["passed"] for name, v in verdicts.items() if "fusion" not in name)
    assert "        -" in bench.format_table(rows).splitlines()[-1]
