"""The trackers of the loop's events (``jaxdqn.host.trackers``): each returns the rows it adds,
and the latest evaluation and the red flags are kept as the run's summary reads them."""

from jaxdqn.host.loop import Progress
from jaxdqn.host.trackers import LatestEvaluations, RedFlags


def event(rows, step=100):
    return Progress(step=step, rows=rows, state=None, checkpoint=None, reward_stats=None)


def test_the_latest_evaluation_of_each_member_is_kept():
    latest = LatestEvaluations()
    assert latest.observe(event([{"step": 50, "seed": 0, "eval_return": 1.0}]), []) == []
    latest.observe(
        event([{"step": 100, "seed": 0, "eval_return": 3.0}, {"step": 100, "seed": 1, "eval_return": 2.0}]), []
    )
    latest.observe(event([{"step": 150, "seed": 1, "episodic_return": 9.0}]), [])  # no evaluation: nothing changes
    assert latest.by_member == {0: 3.0, 1: 2.0}


def test_red_flags_add_the_monitors_rows_and_keep_those_of_before_a_resume():
    class Monitor:
        def observe(self, rows, reward_stats):
            return [{"step": r["step"], "seed": r["seed"], "red_flag": "x"} for r in rows if r.get("loss", 0) > 10]

    earlier = [{"step": 10, "seed": 0, "red_flag": "y"}]
    flags = RedFlags(Monitor(), earlier)
    added = flags.observe(event([]), [{"step": 100, "seed": 1, "loss": 20.0}, {"step": 100, "seed": 0, "loss": 1.0}])
    assert added == [{"step": 100, "seed": 1, "red_flag": "x"}]
    assert flags.flags == [*earlier, *added]
    assert earlier == [{"step": 10, "seed": 0, "red_flag": "y"}]  # the caller's list is not changed
