"""benchmarks/accuracy_cost.py: its rows, CSV columns, Pareto front and order fit."""
import csv
import importlib.util
import os

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
_spec = importlib.util.spec_from_file_location(
    "accuracy_cost", os.path.join(HERE, "..", "benchmarks", "accuracy_cost.py"))
A = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(A)


def test_pareto_front_hand_made():
    # (cost, error): a dominated point, a tie on cost, a NaN and a duplicate pair
    cost = [1.0, 2.0, 2.0, 3.0, 4.0, 0.5, np.nan, 5.0]
    err = [0.5, 0.2, 0.3, 0.25, 0.01, 0.9, 0.001, 0.01]
    #       front front  no    no     front front  no(NaN) no (dominated by 4.0)
    want = [True, True, False, False, True, True, False, False]
    assert A.pareto_front(cost, err).tolist() == want


def test_convergence_order_synthetic():
    dx = np.array([0.04, 0.02, 0.01, 0.005])
    assert abs(A.convergence_order(dx, 3.0 * dx ** 2) - 2.0) < 1e-12
    rng = np.random.default_rng(0)
    noisy = 0.7 * dx ** 1.5 * np.exp(rng.normal(0, 0.02, dx.size))
    assert abs(A.convergence_order(dx, noisy) - 1.5) < 0.1
    assert np.isnan(A.convergence_order([0.01], [0.1]))
    assert np.isnan(A.convergence_order([0.01, 0.02], [0.0, np.nan]))


def test_two_tiny_rows_and_csv(tmp_path):
    base = A.CASES["taylor_green"]["base"]
    rows = [A.run_row(dict(case="taylor_green", quick=True, config=dict(base, n=12))),
            # a scene error (grad-h needs variable h and a summation density) is a row
            # with its message, not a crash
            A.run_row(dict(case="taylor_green", quick=True,
                           config=dict(base, n=12, smoothing="constant", grad_h=True)))]
    ok, bad = rows
    assert ok["status"] == "ok", ok["message"]
    assert ok["particles"] == 144 and ok["steps"] > 0 and ok["error"] > 0
    assert ok["wall_per_t"] > 0 and ok["compile_s"] > 0 and ok["rss_mib"] > 0
    assert ok["oneoff_s"] >= 0 and ok["k_used"] >= 1
    assert bad["status"] == "scene_error" and "grad-h" in bad["message"]
    path = tmp_path / "results.csv"
    A.write_csv(rows, path)
    with open(path) as fh:
        back = list(csv.DictReader(fh))
    assert list(back[0]) == A.COLUMNS
    for col in ("error", "wall_per_t", "cpu_per_t", "oneoff_s", "compile_s", "rss_mib", "particles", "steps",
                "kernel", "dtype", "integrator", "density", "status", "message"):
        assert col in A.COLUMNS
    assert back[1]["status"] == "scene_error"
    assert A.cheapest(back, "taylor_green", 1e9)["label"] == "n=12"


def test_plan_varies_one_factor_at_a_time():
    for case in A.CASES:
        base = A.CASES[case]["base"]
        for c in A.plan(case, quick=False):
            diff = [k for k in A.FACTORS if c[k] != base[k]]
            # at most: n plus one factor (grad-h comes with variable h and summation)
            assert len([k for k in diff if k not in ("n", "smoothing", "density")]) <= 1, c
