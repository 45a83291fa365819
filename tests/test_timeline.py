"""The timeline rule, hand-computed (the one copy the env, the oracle and the runtime use)."""

import pytest

from edge_buffet.core.timeline import ACCOUNTINGS, credit_at, credits, ready_frame

N, L, B = "new", "latest", "before"


def test_paper_credits_the_decision_frame_with_its_own_prediction():
    # a detector that blocks 2 frames, decided on frame 5 of a sequence of 10 (0..9)
    assert credits("paper", 5, 2, 10, N, L, B) == [
        (5, N, L, True),
        (6, L, B, False),
        (7, L, B, False),
    ]


def test_streaming_credits_the_new_prediction_when_it_is_ready():
    assert credits("streaming", 5, 2, 10, N, L, B) == [
        (5, L, B, False),
        (6, L, B, False),
        (7, N, L, True),
    ]
    assert ready_frame(5, 2) == 7


def test_a_detector_that_blocks_nothing_covers_its_own_frame_only():
    for acc in ACCOUNTINGS:
        assert credits(acc, 3, 0, 10, N, L, B) == [(3, N, L, True)]


def test_at_the_end_of_a_sequence():
    # blocks 3 on frame 7 of 0..9: frames 7, 8, 9 covered; the result would be ready on
    # frame 10, after the sequence: streaming never credits it, paper does on frame 7
    assert credits("paper", 7, 3, 10, N, L, B) == [
        (7, N, L, True),
        (8, L, B, False),
        (9, L, B, False),
    ]
    assert credits("streaming", 7, 3, 10, N, L, B) == [
        (7, L, B, False),
        (8, L, B, False),
        (9, L, B, False),
    ]
    # ready exactly on the last frame: it counts there
    assert credits("streaming", 7, 2, 10, N, L, B)[-1] == (9, N, L, True)
    # the last frame itself: only it is covered
    assert credits("streaming", 9, 1, 10, N, L, B) == [(9, L, B, False)]
    assert credits("paper", 9, 1, 10, N, L, B) == [(9, N, L, True)]


def test_every_frame_is_covered_once():
    for acc in ACCOUNTINGS:
        for k in range(5):
            t, end, frames = 0, 12, []
            while t < end:
                frames += [c[0] for c in credits(acc, t, k, end, N, L, B)]
                t = ready_frame(t, k) + 1
            assert frames == list(range(end)), (acc, k)


def test_an_unknown_accounting_is_refused():
    with pytest.raises(ValueError, match="accounting must be one of"):
        credits("eventual", 0, 1, 5, N, L, B)


def test_credit_at_is_the_frame_s_entry_of_credits():
    for acc in ACCOUNTINGS:
        for t, k, end in [(0, 0, 5), (5, 2, 10), (7, 3, 10), (7, 2, 10), (9, 1, 10), (2, 9, 4)]:
            whole = credits(acc, t, k, end, N, L, B)
            for entry in whole:
                assert credit_at(acc, t, k, end, entry[0], N, L, B) == entry
    # frame by frame, the frames so far (what a runtime scoring as frames come knows):
    # the paper accounting's entry for a frame does not depend on when the next decision is
    for f in range(5, 9):
        assert (
            credit_at("paper", 5, f - 5, f + 1, f, N, L, B)
            == credits("paper", 5, 3, 10, N, L, B)[f - 5]
        )
    with pytest.raises(ValueError, match="is not covered"):
        credit_at("paper", 5, 2, 10, 8, N, L, B)
