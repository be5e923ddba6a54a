"""The README's Python quickstart runs and prints what it promises; the demo's numbers are
the peer's (FElupe) on the paper beam."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_opens_with_the_two_setup_commands():
    text = README.read_text()
    first = re.search(r"```bash\n(.*?)```", text, re.S).group(1).strip().splitlines()
    assert first[0].startswith("python3 -m pip install . && ") and "demo" in first[0]
    assert "pytest" in first[1] and '".[test]"' in first[1]
    ci = (README.parent / ".ci" / "run").read_text()
    assert "python3 -m pytest -q tests" in ci


def test_python_quickstart_runs(capsys):
    text = README.read_text()
    block = text.split("## Python quickstart", 1)[1]
    code = re.search(r"```python\n(.*?)```", block, re.S).group(1)
    ns: dict = {}
    exec(compile(code, "README quickstart", "exec"), ns)
    sol = ns["sol"]
    # FElupe gives uz = 29.850 mm at x = 40 mm on the top edge for this case
    assert abs(sol.keypoints[-1, 0, 2] - 29.850) < 1e-3
    assert "[" in capsys.readouterr().out


def test_demo_main_reports_the_paper_beam():
    from softscope.commands.demo import main

    res = main(levels=10)
    homog = np.array(res["cases"]["homogeneous"]["uz_full_lift_mm"])
    box = np.array(res["cases"]["stiff box"]["uz_full_lift_mm"])
    np.testing.assert_allclose(homog, [4.962, 11.412, 17.894, 24.360], atol=2e-3)
    np.testing.assert_allclose(box, [8.943, 19.156, 29.445, 29.850], atol=2e-3)
    assert res["cases"]["stiff box"]["x10_moduli_max_change_mm"] < 1e-8
    assert abs(res["cases"]["stiff box"]["x10_moduli_force_ratio"] - 10) < 1e-6
