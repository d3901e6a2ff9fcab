"""The README's model example runs as written: saved as a file, named as module:factory on the command line."""
import json
import re
import subprocess
import sys
from pathlib import Path

import pytest
from tests.hang import HANG_S

REPO = Path(__file__).resolve().parents[1]


def readme_model() -> str:
    text = (REPO / "README.md").read_text()
    after = text.split("save it as `height_model.py`", 1)[1]
    return re.search(r"```python\n(.*?)```", after, re.S).group(1)


def test_readme_model_example_evaluates(tmp_path):
    (tmp_path / "height_model.py").write_text(readme_model())
    script = Path(sys.executable).with_name("affviz")   # the installed console script, run from the model's folder
    r = subprocess.run([str(script), "eval", str(REPO / "static" / "demo"), "--model", "height_model:create",
                        "--split", "test", "--json"], cwd=tmp_path, capture_output=True, text=True, timeout=HANG_S)
    assert r.returncode == 0, r.stderr
    [ev] = json.loads(r.stdout)
    from affviz.evaluation import evaluate
    from affviz.formats import open_dataset
    from tests.plugin_models import HeightModel

    want = evaluate(open_dataset(REPO / "static" / "demo"), HeightModel(), split="test", progress=False)
    assert ev["model"] == "height" and len(ev["rows"]) == len(want.rows) > 0
    assert ev["tables"]["overall"]["auc"] == pytest.approx(want.tables["overall"]["auc"], abs=1e-12)
