"""The run's garbage collection at a fixed point of the cycle (runtime/gcpolicy.py)."""

from __future__ import annotations

import gc
import json

from trms_hil.runtime.gcpolicy import CycleCollector


class _Gc:
    """The collector's view of ``gc``, driven by the test: an allocation count and a log
    of the collections asked for."""

    def __init__(self) -> None:
        self.count = 0
        self.collected: list[int] = []
        self.enabled = True

    def get_count(self) -> tuple[int, int, int]:
        return (self.count, 0, 0)

    def collect(self, gen: int) -> int:
        self.collected.append(gen)
        self.count = 0
        return 0

    def disable(self) -> None:
        self.enabled = False

    def enable(self) -> None:
        self.enabled = True


def _collector(fake: _Gc) -> CycleCollector:
    return CycleCollector(get_count=fake.get_count, collect=fake.collect, thresholds=(700, 10, 10),
                          disable=fake.disable, enable=fake.enable)  # fmt: skip


def test_collects_on_cpythons_schedule_and_only_when_polled():
    fake = _Gc()
    c = _collector(fake)
    assert not fake.enabled  # the automatic collector is off during the run
    fake.count = 699
    c.poll()
    assert fake.collected == []  # below the young generation's threshold: nothing
    for _ in range(100):
        fake.count = 700
        c.poll()
    # generation 1 every 10th young collection, generation 2 every 10th of those
    assert fake.collected.count(2) == 1 and fake.collected[99] == 2
    assert fake.collected.count(1) == 9 and fake.collected[9] == 1 and fake.collected[19] == 1
    assert fake.collected.count(0) == 90
    assert c.collections == [90, 9, 1]
    c.close()
    c.close()
    assert fake.enabled


def test_a_lockstep_run_leaves_the_collector_on_and_counts_its_collections(tmp_path,
                                                                           servo_artifact):
    from trms_hil.cli import main

    assert gc.isenabled()
    code = main(["demo", "--link", "inproc", "--controller", str(servo_artifact), "--no-rerun",
                 "--duration", "3", "--out", str(tmp_path / "run"), "--json"])  # fmt: skip
    assert code == 0
    assert gc.isenabled()
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    young, middle, full = summary["counters"]["gc"]["collections"]
    assert young >= middle >= full >= 0
