"""The bus's acceptance rule (gcs.links.zenoh.latest.judge): newest by (stamp, seq), and no
stamp far ahead of the receiver's clock."""

from __future__ import annotations

from typing import NamedTuple

import pytest

from gcs.links.zenoh.latest import STAMP_AHEAD_LIMIT_S, Verdict, judge

U32_MAX = 0xFFFFFFFF


class Held(NamedTuple):
    t_sim_s: float
    seq: int


def test_first_message_and_later_ones_are_newer():
    assert judge(None, 3.0, 7, anchor_s=3.0) is Verdict.NEWER
    assert judge(Held(3.0, 7), 3.3, 8, anchor_s=3.3) is Verdict.NEWER
    assert judge(Held(3.0, 7), 3.0, 8, anchor_s=3.0) is Verdict.NEWER  # same stamp: seq decides


def test_repeats_and_older_stamps_are_stale():
    assert judge(Held(3.0, 7), 3.0, 7, anchor_s=3.0) is Verdict.STALE
    assert judge(Held(3.0, 7), 2.7, 100, anchor_s=3.0) is Verdict.STALE


def test_a_restarted_sender_numbering_from_zero_is_newer_at_once():
    """seq 0 again, but the swarm's clock went on: its first message wins."""
    assert judge(Held(30.0, 99), 31.2, 0, anchor_s=31.2) is Verdict.NEWER


def test_a_forged_jump_in_seq_holds_only_its_own_stamp():
    forged = Held(12.0, U32_MAX)  # forged at the current stamp with the largest seq
    assert judge(forged, 12.0, 40, anchor_s=12.0) is Verdict.STALE  # the real one at that stamp loses
    assert judge(forged, 12.3, 41, anchor_s=12.3) is Verdict.NEWER  # ... and its next step wins again


def test_a_stamp_far_ahead_of_the_clock_is_refused_whatever_it_follows():
    assert judge(None, 10.0 + STAMP_AHEAD_LIMIT_S + 0.01, 0, anchor_s=10.0) is Verdict.AHEAD
    assert judge(Held(9.7, 3), 1e300, 4, anchor_s=10.0) is Verdict.AHEAD
    assert judge(Held(9.7, 3), 10.0 + STAMP_AHEAD_LIMIT_S, 4, anchor_s=10.0) is Verdict.NEWER  # at the limit
    # so a forged message can hold a sender's place for at most the limit of sim time:
    forged = Held(10.0 + STAMP_AHEAD_LIMIT_S, U32_MAX)
    assert judge(forged, 10.0 + STAMP_AHEAD_LIMIT_S + 0.3, 0, anchor_s=10.3 + STAMP_AHEAD_LIMIT_S) is Verdict.NEWER


def test_a_held_message_beyond_the_limit_gives_way_once_the_clock_is_known():
    far = Held(1e6, U32_MAX)  # taken before the receiver knew its clock
    assert judge(far, 5.3, 0, anchor_s=None) is Verdict.STALE
    assert judge(far, 5.3, 0, anchor_s=5.0) is Verdict.NEWER
    assert judge(far, 5.0 + 2 * STAMP_AHEAD_LIMIT_S, 0, anchor_s=5.0) is Verdict.AHEAD


def test_without_an_anchor_only_the_order_counts():
    assert judge(None, 1e9, 0, anchor_s=None) is Verdict.NEWER
    assert judge(Held(1.0, 0), 0.5, 1, anchor_s=None) is Verdict.STALE


@pytest.mark.parametrize("limit", [0.3, 5.0])
def test_the_limit_is_a_parameter(limit):
    assert judge(None, 1.0 + limit * 1.01, 0, anchor_s=1.0, limit_s=limit) is Verdict.AHEAD
    assert judge(None, 1.0 + limit * 0.99, 0, anchor_s=1.0, limit_s=limit) is Verdict.NEWER
