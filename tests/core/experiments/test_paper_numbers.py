"""The published numbers in paper_numbers.py are the ones in docs/results/paper_table2.csv."""

from __future__ import annotations

import csv
from pathlib import Path

from a2pr_core.experiments import paper_numbers as pn

CSV = Path(__file__).resolve().parents[3] / "docs" / "results" / "paper_table2.csv"


def _rows() -> dict[str, dict[str, str]]:
    lines = [line for line in CSV.read_text().splitlines() if line and not line.startswith("#")]
    return {r["task"]: r for r in csv.DictReader(lines)}


def test_a2pr_table2_is_the_csv():
    rows = _rows()
    gym = [t for t in rows if t.split("-")[0] in ("halfcheetah", "hopper", "walker2d")]
    assert len(gym) == 12 and set(gym) == set(pn.A2PR_2024.scores) == set(pn.A2PR_2024_SE)
    for task in gym:
        mean, se = (float(x) for x in rows[task]["A2PR"].split(" ± "))
        assert (pn.A2PR_2024.scores[task], pn.A2PR_2024_SE[task]) == (mean, se), task
        assert pn.table2(task, "td3bc") == float(rows[task]["TD3+BC"]), task
        assert pn.table2(task, "iql") == float(rows[task]["IQL"]), task
        assert pn.table2(task, "a2pr") == mean
    # TD3+BC's own paper and A2PR's quote of it agree; IQL's differ where the CSV says so.
    assert pn.A2PR_TABLE2_BASELINES["td3bc"] == pn.TD3BC_2021.scores
    assert {t for t in pn.IQL_2022.scores if pn.IQL_2022.scores[t] != pn.table2(t, "iql")} == {
        "hopper-medium",
        "walker2d-medium-replay",
    }
    assert pn.paper_scores("hopper-medium-replay", "a2pr") == [(101.54, pn.A2PR_2024)]
    assert str(pn.table2("maze", "a2pr")) == "nan"
