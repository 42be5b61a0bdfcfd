"""scripts/plan_vs_optimized.py: the picture of planned against optimised paths, and its errors."""

import importlib.util
import json
from pathlib import Path

import numpy as np

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "plan_vs_optimized.py"


def _main():
    spec = importlib.util.spec_from_file_location("plan_vs_optimized", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.main


def test_writes_the_picture_and_names_e_from_the_report(tmp_path, capsys):
    rng = np.random.default_rng(0)
    plan = rng.uniform(0, 4, size=(30, 3, 3))
    np.savez(tmp_path / "plan.npz", positions=plan)
    np.savez(tmp_path / "optimized.npz", positions=plan + 0.1)
    (tmp_path / "report.json").write_text(json.dumps({"optimization": {"cost": [10.0, 2.0], "passes": 4,
                                                                       "converged": True}}))
    assert _main()([str(tmp_path)]) == 0
    import matplotlib.image

    img = matplotlib.image.imread(tmp_path / "plan_vs_optimized.png")
    assert img.ndim == 3 and img.shape[0] > 300 and img.shape[1] > 600
    assert "wrote" in capsys.readouterr().out


def test_a_missing_or_mismatched_file_is_one_line_and_status_2(tmp_path, capsys):
    np.savez(tmp_path / "plan.npz", positions=np.zeros((10, 2, 3)))
    assert _main()([str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "optimized.npz" in err
    np.savez(tmp_path / "optimized.npz", positions=np.zeros((11, 2, 3)))
    assert _main()([str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "differ in shape" in err
    assert not (tmp_path / "plan_vs_optimized.png").exists()
