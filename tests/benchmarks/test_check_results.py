"""benchmarks/check_results.py: RESULTS.md's headline digits read, a re-run compared at the published places."""

import importlib.util
import sys
from pathlib import Path

spec = importlib.util.spec_from_file_location(
    "check_results", Path(__file__).parents[2] / "benchmarks" / "check_results.py"
)
check_results = sys.modules["check_results"] = importlib.util.module_from_spec(spec)
spec.loader.exec_module(check_results)

TABLE = """## Headline numbers

| key | result | frustum acc / inside IoU | success | median RTE / RRE | section |
|---|---|---|---|---|---|
| `a` | one row | 93.27% / 50.77% | **9.4%** | 4.11 m / 13.1 deg | [x](#x) |
| `b` | no labels | | 4.7% | 2.94 m / 12.04 deg | [x](#x) |

## Next
| not | the headline |
"""


def metrics(accuracy=0.932663, iou=0.50767, success=0.09375, rte=4.10725, rre=13.1165):
    solver = {"success_rate": success, "rte_median": rte, "rre_median": rre}
    return {"frustum_accuracy": accuracy, "frustum_iou": iou, "solvers": {"S": solver}}


def test_the_headline_table_is_read_by_its_keys():
    rows = check_results.headline(TABLE)
    assert list(rows) == ["a", "b"]
    assert rows["a"]["success"] == "**9.4%**"
    assert check_results.published_numbers(rows["a"]["median RTE / RRE"]) == ["4.11", "13.1"]


def test_a_rerun_is_compared_at_the_published_places():
    rows = check_results.headline(TABLE)
    assert check_results.compare(rows["a"], metrics()) == []
    assert check_results.compare(rows["a"], metrics(success=0.125, rre=13.04)) == [
        ("success", "9.4", "12.5"),
        ("median RTE / RRE", "4.11 / 13.1", "4.11 / 13.0"),
    ]
    # an empty cell is not compared
    assert check_results.compare(rows["b"], metrics(success=0.0467, rte=2.94, rre=12.04)) == []


def test_every_key_of_results_md_is_known_to_the_checker():
    table = check_results.headline(check_results.RESULTS.read_text())
    assert set(table) == set(check_results.ROWS)
