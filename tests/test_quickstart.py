"""The README's quickstart is examples/quickstart.py verbatim, and it runs and says what it promises."""

import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_readme_quickstart_is_the_example_file():
    readme = (ROOT / "README.md").read_text()
    block = re.search(r"## Quickstart.*?```python\n(.*?)```", readme, re.S).group(1)
    source = (ROOT / "examples" / "quickstart.py").read_text()
    body = source.split('"""', 2)[2].lstrip("\n")  # the file without its docstring
    assert block.strip() == body.strip()


def test_the_quickstart_reports_the_hierarchy():
    out = subprocess.run(
        [sys.executable, str(ROOT / "examples" / "quickstart.py")], capture_output=True, text=True, check=True
    ).stdout
    # the cap is satisfiable: feasible, or not settled where its limit straddles tol (an AVX2 CPU's trajectory:
    # shift 6.9e-4, limit 6.4e-4 +- 5.4e-3), never infeasible; the floor is infeasible
    assert re.search(r"level 0 \(priority 0\): (feasible|not settled)", out), out
    assert "level 1 (priority 1): infeasible" in out
    # the floor misses by 0.3 on each of its 26 rows: shift sqrt(26) * 0.3 = 1.53, within 10% at this budget
    shift = float(
        re.search(r"level 1 \(priority 1\): infeasible: violation \S+ being minimized \(shift ≈ ([0-9.]+),", out)[1]
    )
    assert abs(shift / (0.3 * 26**0.5) - 1) < 0.1
    cap = float(re.search(r"max f: (\S+) \(cap", out)[1])
    assert cap < 0.51
