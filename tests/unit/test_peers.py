"""The peer table: capped, least recently heard evicted first, the signed ground station never;
a token bucket per sender; one parameter list per sender, one a second, four at once."""

from __future__ import annotations

import pytest

from vehicles.peers import MAX_LISTS, PARAM_LIST_INTERVAL_S, PeerTable


def addr(k: int) -> tuple[str, int]:
    return ("127.0.0.1", 20000 + k)


def test_cap_evicts_the_least_recently_heard_stranger_never_a_signed_peer_or_an_out():
    out = ("127.0.0.1", 14550)
    t = PeerTable([out], max_peers=4, timeout_s=10.0)
    gcs = t.admit(addr(0), 0.0)
    t.signed(gcs, 0.0)
    for k in range(1, 4):
        t.admit(addr(k), float(k))
    assert len(t) == 4 and t.targets[0] == out
    for k in range(4, 900):  # 896 strangers, one datagram each
        assert t.admit(addr(k), 5.0 + k * 1e-3) is not None
        t.admit(out, 5.0)
    assert len(t) == 4 and t.evicted == 896
    assert addr(0) in t.targets and out in t.targets and len(t.targets) == 5
    assert addr(899) in t.targets and addr(1) not in t.targets  # the newest kept, the oldest gone


def test_a_table_full_of_signed_peers_refuses_newcomers_until_their_signature_is_old():
    t = PeerTable(max_peers=2, timeout_s=10.0)
    for k in range(2):
        t.signed(t.admit(addr(k), 0.0), 0.0)
    assert t.admit(addr(5), 1.0) is None and t.evicted == 1 and len(t) == 2
    assert t.admit(addr(5), 10.5) is not None  # signed 10.5 s ago: no longer protected


def test_prune_forgets_silent_peers_and_their_lists():
    t = PeerTable(timeout_s=10.0)
    p = t.admit(addr(1), 0.0)
    assert t.start_list(p, 0.0) and not t.start_list(p, 0.0) and t.lists == 1
    t.admit(addr(2), 5.0)
    assert t.prune(10.5) == [addr(1)] and t.targets == [addr(2)] and t.lists == 0


def test_parameter_lists_are_rate_limited_per_sender_and_capped_over_all():
    t = PeerTable()
    p = t.admit(addr(1), 0.0)
    assert t.start_list(p, 0.0)
    t.end_list(p)
    assert not t.start_list(p, PARAM_LIST_INTERVAL_S / 2)  # done, but too soon for the next
    assert t.start_list(p, PARAM_LIST_INTERVAL_S)
    others = [t.admit(addr(k), 0.0) for k in range(2, 2 + MAX_LISTS)]
    started = [t.start_list(q, 5.0) for q in others]  # many source ports: no more lists at once
    assert started == [True] * (MAX_LISTS - 1) + [False] and t.lists == MAX_LISTS


def test_token_bucket_refills_at_its_rate_up_to_its_burst():
    t = PeerTable(rate_msgs_s=100.0, burst_msgs=50.0)
    p = t.admit(addr(1), 0.0)
    assert t.allowance(p, 0.0) == 50
    t.spend(p, 50)
    assert t.allowance(p, 0.0) == 0
    assert t.allowance(p, 0.1) == 10
    assert t.allowance(p, 100.0) == 50


def test_bad_settings_are_refused():
    with pytest.raises(ValueError):
        PeerTable(max_peers=0)
