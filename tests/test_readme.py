"""The README's code stays true: its example task is the shipped file, and its
improver example runs."""

import re
from pathlib import Path

README = (Path(__file__).parents[1] / "README.md").read_text()
TASK_FILE = Path(__file__).parents[1] / "experiments" / "finite_plate.py"


def _python_block(after_heading: str) -> str:
    section = README.split(after_heading, 1)[1]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


def test_the_example_task_in_the_readme_is_the_shipped_file():
    block = _python_block("## Writing a task")
    assert block.strip() in TASK_FILE.read_text()
    assert len(block.strip().splitlines()) <= 45


def test_the_improver_example_runs_and_learns():
    namespace = {}
    exec(compile(_python_block("## Writing an improver"), "README", "exec"), namespace)
    returns = namespace["metrics"].expected_return[:, 0]
    assert returns.shape == (10,)
    assert float(returns[-3:].mean()) > float(returns[0])
