"""The lockstep core (aosim/runtime/lockstep.py) without processes, threads or a bus: milliseconds."""

from __future__ import annotations

from aosim.compose.manifest import Edge
from aosim.runtime.lockstep import Lockstep

# the graph of tests/manifests/loop.toml: src -> mix (feedback mix.out@1) -> sink <- src; big -> bigsink
ORDER = ["src", "mix", "sink", "bigsink", "big"]
INPUTS = {
    "src": {},
    "big": {},
    "mix": {"x": [Edge("src", "out")], "feedback": [Edge("mix", "out", 1)]},
    "sink": {"x": [Edge("mix", "out"), Edge("src", "out")]},
    "bigsink": {"x": [Edge("big", "out")]},
}
CONSUMERS = {
    ("src", "out"): [("mix", "x", 0), ("sink", "x", 0)],
    ("mix", "out"): [("mix", "feedback", 1), ("sink", "x", 0)],
    ("big", "out"): [("bigsink", "x", 0)],
}


def core(services, window=3):
    return Lockstep(ORDER, services, INPUTS, CONSUMERS, window)


def test_local_order_follows_the_plan_and_remote_edges_are_found():
    ls = core(["sink", "mix", "big"])
    assert ls.local == ["mix", "sink", "big"]
    assert ls.remote_sources == [("src", "out")]
    assert ls.remote_consumers == {"mix": (), "sink": (), "big": ("bigsink",)}
    assert ls.all_remote_consumers == ("bigsink",)
    # mix reads its own output one iteration later: kept (and copied); sink reads it at once
    assert ls.keep == {("src", "out"): 0, ("mix", "out"): 1}
    assert ls.needs_copy(("mix", "out")) and not ls.needs_copy(("src", "out"))
    assert not ls.keeps(("big", "out"))


def test_a_delayed_edge_reads_nothing_before_its_first_frame():
    e = Edge("mix", "out", 1)
    assert Lockstep.source_iteration(e, 0) is None
    assert Lockstep.source_iteration(e, 5) == 4
    assert Lockstep.source_iteration(Edge("src", "out"), 0) == 0


def test_history_is_kept_exactly_as_long_as_the_largest_delay_needs():
    ls = core(ORDER)
    for k in range(4):
        ls.record(("mix", "out"), k, f"mix{k}")
        ls.record(("src", "out"), k, f"src{k}")
        ls.forget(k)
        assert ls.history(("src", "out"), k) == f"src{k}"
        assert ls.history(("mix", "out"), k) == f"mix{k}"
        if k:
            assert ls.history(("mix", "out"), k - 1) == f"mix{k - 1}"  # kept: j >= k - delay
    # after iteration 3: mix.out (delay 1) keeps 2 and 3, src.out (delay 0) keeps 3
    assert sorted(ls._history[("mix", "out")]) == [2, 3]
    assert sorted(ls._history[("src", "out")]) == [3]


def test_remote_frames_are_released_once_the_most_delayed_local_consumer_used_them():
    ls = core(["mix", "sink"])
    assert ls.remote_delay == {("src", "out"): 0}
    assert ls.release_through(("src", "out"), 7) == 7


def test_credits_hold_a_producer_to_the_window_of_its_slowest_remote_consumer():
    ls = core(["big"], window=2)
    assert ls.may_start("big", 0) and ls.may_start("big", 1)  # k - window < 0: no credit needed
    assert not ls.may_start("big", 2)
    assert ls.note_progress("bigsink", 0)
    assert not ls.note_progress("bigsink", 0)  # old news
    assert ls.may_start("big", 2) and not ls.may_start("big", 3)
    assert not ls.drained(5)
    ls.note_progress("bigsink", 4)
    assert ls.drained(5)


def test_two_processes_in_lockstep_never_run_further_apart_than_the_window():
    """Two cores, one per process, exchanging frames and progress by hand: the producer may run ahead
    of its consumer by at most ``window`` iterations, and every frame is read once, in order."""
    window, n = 3, 40
    prod, cons = core(["big"], window), core(["bigsink"], window)
    assert cons.remote_sources == [("big", "out")]
    inbox, read, k_prod, k_cons, lead = {}, [], 0, 0, 0
    for tick in range(10 * n):
        if k_prod < n and prod.may_start("big", k_prod):
            inbox[k_prod] = f"frame{k_prod}"  # published
            k_prod += 1
        if tick % 3 == 0 and k_cons < n and k_cons in inbox:  # the consumer is three times slower
            j = Lockstep.source_iteration(INPUTS["bigsink"]["x"][0], k_cons)
            read.append(inbox[j])
            for old in [i for i in inbox if i <= cons.release_through(("big", "out"), k_cons)]:
                del inbox[old]
            prod.note_progress("bigsink", k_cons)  # its progress report
            k_cons += 1
        lead = max(lead, k_prod - k_cons)
    assert read == [f"frame{k}" for k in range(n)]
    assert lead <= window + 1 and prod.drained(n) and not inbox


def test_only_outputs_read_in_another_process_go_on_the_bus():
    everything = core(ORDER)
    assert not any(everything.read_elsewhere(k) for k in CONSUMERS)  # one process: nothing leaves it
    split = core(["src", "mix"])
    assert split.read_elsewhere(("src", "out")) and split.read_elsewhere(("mix", "out"))
    assert not split.read_elsewhere(("big", "out"))
