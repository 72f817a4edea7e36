"""A demo whose rig never armed did not do its job: exit 1 and the reason on stderr.

The demo asks to arm at the start; when no transition reaches RUNNING (the rig did not
stream the fresh periods arming needs within ``arm_timeout_s``, or the run ended first) the
controller never ran, and Table 5 is empty. A loaded machine did that to a 4 s real-time
demo (77 of 341 periods missed): it exited 0 with final state DISARMED. Here the outcome
is built from the loop's own records (a RunSummary), and once end to end: a lockstep demo
that arms exits 0 with an accepted arm result."""

from __future__ import annotations

import json

from trms_hil.cli import main
from trms_hil.cli.demo import _not_armed
from trms_hil.runtime.service import RunSummary


def _summary(transitions, arm_results, exit_reason="duration reached") -> RunSummary:
    return RunSummary(run_dir="x", wall_s=1.0, sim_s=4.0, cycles=400, final_state="DISARMED",
                      failsafe_reason="NONE", transitions=transitions, counters={},
                      exit_reason=exit_reason, arm_results=arm_results)  # fmt: skip


def test_an_expired_arm_is_the_reason():
    s = _summary([], [{"t_s": 3.01, "accepted": False, "why": "rig not ready within 3 s"}])
    assert _not_armed(s) == "rig not ready within 3 s"


def test_a_run_that_ends_before_the_arm_says_so():
    assert _not_armed(_summary([], [], "stopped")) == "the run ended (stopped) before the rig armed"


def test_a_run_that_ran_is_armed_even_if_it_later_failed_safe():
    ran = [{"t_s": 0.1, "from": "DISARMED", "to": "ARMED", "why": "rig armed"},
           {"t_s": 0.1, "from": "ARMED", "to": "RUNNING", "why": "controller running"},
           {"t_s": 2.0, "from": "RUNNING", "to": "FAILSAFE", "why": "x"}]  # fmt: skip
    assert _not_armed(_summary(ran, [{"t_s": 0.1, "accepted": True, "why": "rig armed"}])) == ""


def test_the_summary_records_the_arm_result(tmp_path, capsys):
    code = main(["demo", "--link", "inproc", "--no-rerun", "--duration", "1", "--json",
                 "--out", str(tmp_path / "run")])  # fmt: skip
    capsys.readouterr()
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert code == 0
    assert summary["arm_results"] == [{"t_s": summary["transitions"][0]["t_s"],
                                       "accepted": True, "why": "rig armed"}]  # fmt: skip
