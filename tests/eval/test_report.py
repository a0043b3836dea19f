"""The evaluation's report: the results table (eval/report.py)."""

from __future__ import annotations

from handprior_runtime.eval.report import results_table


def test_results_table_layout():
    rows = [("A", {"fid": 1.23456, "diversity": 0.5, "fps": 999.7, "mpjpe_cm": 1.0, "root_err_deg": 2.0, "jerk": 0.01}),
            ("B", {"fid": float("nan")})]
    table = results_table(rows, bold="A").splitlines()
    assert table[0] == "| Method | FID ↓ | Diversity ↑ | FPS ↑ | MPJPE (cm) ↓ | Root Err (deg) ↓ | Vel. Smooth. ↓ |"
    assert table[2] == "| **A** | 1.235 | 0.500 | 1000 | 1.000 | 2.000 | 0.0100 |"
    assert table[3] == "| B | – | – | – | – | – | – |"
