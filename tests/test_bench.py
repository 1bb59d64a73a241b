"""bench.py at its smallest settings: the table and JSON it writes, FLOP counts and memory against hand
computations, and its bad-input errors. No timing asserts (speed itself is what bench.py reports)."""
import json
import os
import subprocess
import sys

import pytest
import torch

import bench

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    path = str(tmp_path_factory.mktemp("bench") / "bench.json")
    report = bench.main(["--quick", "--json", path])
    with open(path) as f:
        return report, json.load(f)


def test_quick_run_writes_machine_table_and_json(quick):
    report, js = quick
    m = js["machine"]
    assert m["cores"] == os.cpu_count() and m["torch"] == torch.__version__ and m["cpu"]
    assert m["torch_threads"] == 1                                  # --threads default
    sections = {r["section"] for r in js["rows"]}
    assert {"matmul", "train", "infer", "ik", "control", "render", "datagen"} <= sections
    md = bench.Table()
    md.rows = js["rows"]
    assert len(md.markdown().splitlines()) == len(js["rows"]) + 2
    # the full preset is skipped at --quick, and says so instead of vanishing from the table
    assert any(r["what"] == "full preset" and "skipped" in r["note"] for r in js["rows"])


def test_ratios_are_value_over_same_run_baseline(quick):
    _, js = quick
    res, rows = js["results"], {r["what"]: r for r in js["rows"]}
    ik = res["ik"]
    warm = next(r for w, r in rows.items() if w.startswith("warm-started tick"))
    assert warm["ratio"] == pytest.approx(ik["warm_s"] / ik["cold_s"])
    # targets are FK of in-limit joints, so every one is reachable: a warm start must converge on all of them
    assert ik["warm_converged"] == 1.0
    c = res["control"]
    tick = next(r for w, r in rows.items() if w.startswith("Controller.tick"))
    assert tick["ratio"] == pytest.approx(c["tick_s"] / (c["read_s"] + c["ik_s"] + c["write_s"]))
    assert c["ok"] == c["ticks"]                                    # fault-free emulated bus: every cycle succeeds
    t = res["train_tiny"]
    assert t["achieved_flops_per_s"] == pytest.approx(t["flops"] / t["step"]["median"])
    inf = res["infer_tiny"]
    assert inf["steps"] == 10 and inf["realtime_budget_s"] == pytest.approx(4.0)   # 30 actions at 7.5 Hz
    d = res["datagen"]
    assert d["episodes"] == 1 and d["per_episode_s"] > 0


class _Linear(torch.nn.Module):
    """y = W x + b; the step's loss is sum(y), the only input needs no gradient."""

    def __init__(self, i, o):
        super().__init__()
        self.lin = torch.nn.Linear(i, o)

    def forward(self, x, images=None):
        return {"total": self.lin(x).sum()}


def test_flop_count_matches_hand_computation():
    B, i, o = 4, 64, 32
    table = bench.Table()
    r = bench.bench_train("linear", _Linear(i, o), {"x": torch.randn(B, i), "images": torch.zeros(B, 1)}, 1,
                          "adamw", None, table, lambda s: None)
    # forward x W^T: 2 B i o; backward dL/dW = dy^T x: 2 B i o; no dL/dx (x needs no grad)
    assert r["flops"] == 4 * B * i * o
    assert r["params"] == i * o + o


def test_peak_memory_sees_adamw_state():
    # A fresh process so no memory freed by other tests is reused: a 2000x2000 Linear (16 MB of weights) under
    # AdamW must hold grads + exp_avg + exp_avg_sq = 3x the weights on top of them during the step (plus
    # the single-tensor update's temporaries, sqrt(v) and its quotient: up to 2x the largest tensor more).
    code = ("import sys, torch; sys.path.insert(0, '.'); import bench\n"
            "class M(torch.nn.Module):\n"
            "    def __init__(self):\n        super().__init__(); self.lin = torch.nn.Linear(2000, 2000)\n"
            "    def forward(self, x, images=None):\n        return {'total': self.lin(x).sum()}\n"
            "r = bench.bench_train('m', M(), {'x': torch.randn(2, 2000), 'images': torch.zeros(2, 1)}, 1, 'adamw',"
            " None, bench.Table(), lambda s: None)\n"
            "print((r['peak_rss_bytes'] - r['rss_before_bytes']) / (4 * r['params']))\n")
    p = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    extra = float(p.stdout.strip().splitlines()[-1])                # extra resident bytes / weight bytes
    assert 3.0 <= extra < 6.5


def test_full_preset_memory_estimate_uses_the_hub_parameter_count():
    from model import XVLAConfig
    need, n = bench.full_memory_estimate(XVLAConfig.preset("full"), 1, "adamw")
    assert n == 879_482_456                                         # lerobot/xvla-base (fixtures/xvla_full_keys.txt)
    assert need == n * 16 + 3_000_000_000
    need_sgd, _ = bench.full_memory_estimate(XVLAConfig.preset("full"), 2, "sgd")
    assert need_sgd == n * 8 + 6_000_000_000


def test_bad_flags_name_the_value(capsys):
    with pytest.raises(SystemExit):
        bench.main(["--full-batch", "-1"])
    assert "--full-batch -1" in capsys.readouterr().err
    with pytest.raises(ValueError, match="unknown bench preset 'huge'"):
        bench.BenchConfig.preset("huge")
