"""The host loop every batched render runs through (jaxrt.driver): order, overlap, interrupts."""

from jaxrt.driver import HostLoop, pipelined


def test_each_batch_is_folded_once_in_order_after_the_next_is_dispatched():
    events = []
    pipelined(range(4), lambda i: events.append(("dispatch", i)) or f"out{i}",
              lambda i, out: events.append(("fold", i, out)), lambda: events.append(("folded",)))
    # batch i is folded while batch i + 1 runs: dispatch 0, dispatch 1, fold 0, ...; the last alone
    assert events == [("dispatch", 0), ("dispatch", 1), ("fold", 0, "out0"), ("folded",), ("dispatch", 2),
                      ("fold", 1, "out1"), ("folded",), ("dispatch", 3), ("fold", 2, "out2"), ("folded",),
                      ("fold", 3, "out3"), ("folded",)]
    pipelined([], lambda i: i, lambda i, out: events.append("never"))
    assert events[-1] == ("folded",)


def test_ctrl_c_keeps_the_folded_batches_and_drops_the_one_in_flight():
    folded = []

    def dispatch(i):
        if i == 3:
            raise KeyboardInterrupt
        return i

    with HostLoop(False, 5, "batch", "test") as loop:
        pipelined(range(5), dispatch, lambda i, out: folded.append(out), loop.step)
    assert loop.interrupted and folded == [0, 1] and loop.seconds >= 0  # batch 2 was in flight
    with HostLoop(False, 1, "batch", "test") as loop:
        pass
    assert not loop.interrupted


def test_other_errors_are_not_swallowed():
    import pytest

    with pytest.raises(ValueError, match="bad batch"):
        with HostLoop(False, 1, "batch", "test"):
            raise ValueError("bad batch")


def test_steps_are_counted_and_reported_per_stage():
    seen = []
    with HostLoop(False, 3, "batch", "test", on_step=lambda done, total: seen.append((done, total))) as loop:
        pipelined(range(3), lambda i: i, lambda i, out: None, loop.step)
        first = loop.done
        loop.restart(2, "round 1")
        pipelined(range(2), lambda i: i, lambda i, out: None, loop.step)
    assert first == 3 and loop.done == 2 and seen == [(1, 3), (2, 3), (3, 3)]  # on_step: the first stage's
