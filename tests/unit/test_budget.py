"""The budgets of `ddbench reproduce` (ddbench/eval/budget.py): what each keeps of a task, and its cost model."""

from __future__ import annotations

import pytest

from ddbench.errors import UserError
from ddbench.eval.budget import (
    BUDGETS,
    PAPER_MIN_SEEDS,
    TRAIN_MINUTES,
    budget_task,
    check_budget,
    estimate_matrix_s,
    estimate_training_s,
    estimate_tune_s,
    matrix_work,
)
from ddbench.eval.task import cells, load_task
from ddbench.reproduce import TASKS
from ddbench.tune import training_flights


def _shape(cfg):
    """What a table's rows and columns are made of: every (path, payload, speed, wind, scenario, method)."""
    return {(c["trajectory"], c["payload"], c.get("speed"), c["wind"], c["scenario"], c["method"]) for c in cells(cfg)}


@pytest.mark.parametrize("name", TASKS)
def test_paper_trains_five_seeds_quick_keeps_every_row_smoke_is_smaller(name):
    task = load_task(name)
    paper, quick, smoke = (budget_task(task, b) for b in BUDGETS[::-1])
    assert len(paper.train_seeds) >= PAPER_MIN_SEEDS and paper.train_seeds[:len(task.train_seeds)] == task.train_seeds
    assert len(set(paper.train_seeds)) == len(paper.train_seeds)
    assert paper.trials == task.trials and _shape(paper) == _shape(task)
    rows = [{(k[5], k[1], k[3], k[4]) for k in _shape(c)} for c in (quick, task)]   # method, payload, wind, scenario
    assert rows[0] == rows[1] and _shape(quick) <= _shape(task)
    assert quick.trials == 2 and quick.train_seeds == task.train_seeds[:2]
    assert all(m.preset == "tiny" for m in quick.models.values())
    no_speed = [{k[:2] + k[3:] for k in _shape(c)} for c in (smoke, task)]      # smoke flies one short speed
    assert no_speed[0] <= no_speed[1] and len(smoke.train_seeds) == 2
    work = {b: matrix_work(c)["flights"] for b, c in (("paper", paper), ("quick", quick), ("smoke", smoke))}
    assert work["paper"] > work["quick"] >= work["smoke"] > 0
    assert estimate_matrix_s(paper, 2) > estimate_matrix_s(smoke, 2) > 0
    assert load_task(name).train_seeds == task.train_seeds          # the loaded task is not changed


def test_an_unknown_budget_is_a_one_line_error():
    with pytest.raises(UserError, match="--budget: expected one of smoke, quick, paper"):
        check_budget("huge")


def test_training_estimate_packs_the_longest_first():
    gpt, gp = {"type": "gpt", "preset": "cpu"}, {"type": "gp", "preset": "cpu"}
    assert estimate_training_s([], 2) == 0.0
    one = 60 * TRAIN_MINUTES["cpu"]["gpt"]
    assert estimate_training_s([gpt], 2) == one             # one long job: its own time, the other core idle
    assert estimate_training_s([gpt, gpt, gpt, gpt], 2) == 2 * one
    assert estimate_training_s([gpt, gp], 2) == one
    assert estimate_training_s([{"type": "gpt", "preset": "tiny"}], 1) < estimate_training_s([gpt], 1)


def test_tuning_estimate_prices_model_flights_higher_and_spreads_the_studies():
    cfg = budget_task(load_task("paper-sim"), "paper")
    flights = training_flights(cfg, 6)[0]
    plain = estimate_tune_s(cfg, ["PID"], 120, flights, 1)
    assert estimate_tune_s(cfg, ["DM-AC"], 120, flights, 1) > 2 * plain    # a learned model's query per step
    assert estimate_tune_s(cfg, ["PID"] * 4, 120, flights, 2) == pytest.approx(2 * plain)   # 4 studies, 2 workers
