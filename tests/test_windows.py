"""The sliding-window aggregator against a brute-force reference written here, from the rule.

The reference knows nothing of the aggregator's bookkeeping: it lists every window an
episode of length T gets, averages each step over the windows that contain it, and calls a
step final when no way the episode could still go (every possible end) has a window with
that step left to score. Finals are released in step order, so the aggregator must release
exactly the longest final prefix.
"""

from __future__ import annotations

import itertools
import random

import numpy as np
import pytest

from tadpole.server.windows import SlidingWindowReward, Window, window_schedule

W1, W2 = 2000.0, 200.0


def ref_windows(t_len: int, n: int, s: int) -> set[tuple[int, int]]:
    """Brute force: windows [stop - n, stop) for stops n, n+s, ... <= T, and one at T."""
    stops = {e for e in range(1, t_len + 1) if e >= n and (e - n) % s == 0} | {t_len}
    return {(max(0, e - n), e) for e in stops}


def ref_symlog(x: np.ndarray) -> np.ndarray:
    return np.sign(x) * np.log(1.0 + np.abs(x))


def ref_rewards(t_len, n, s, terms) -> np.ndarray:
    """Step k: mean over windows containing k of symlog(w1 align[pos]) + symlog(w2 rec[pos])."""
    out = []
    for k in range(t_len):
        vals = []
        for start, stop in ref_windows(t_len, n, s):
            if start <= k < stop:
                a, r = terms[(start, stop)]
                pos = k - start
                vals.append(ref_symlog(W1 * a[pos]) + ref_symlog(W2 * r[pos]))
        out.append(np.mean(vals))
    return np.array(out)


def ref_final(frames, ended, known_t, n, s, scored) -> set[int]:
    """Steps no possible continuation could still change (all their windows scored)."""
    if ended:
        ends = [frames]
    elif known_t is not None:
        ends = [known_t]
    else:
        ends = list(range(max(frames, 1), frames + n + s + 2))  # later ends add nothing
    final = set()
    for k in range(frames):
        needed = set()
        for t_len in ends:
            needed |= {w for w in ref_windows(t_len, n, s) if w[0] <= k < w[1]}
        # a window stopping past the frames seen so far is not scorable yet
        if needed <= scored:
            final.add(k)
    return final


def random_terms(t_len, n, s, seed):
    rng = np.random.default_rng(seed)
    terms = {}
    for w in sorted(ref_windows(t_len, n, s)):
        length = w[1] - w[0]
        terms[w] = (rng.uniform(0, 1e-3, length), rng.normal(0, 1e-3, length))
    return terms


CASES = [
    (n, s, t_len)
    for n in (1, 2, 4, 8)
    for s in sorted({1, max(1, n // 2), n})
    for t_len in sorted({1, n - 1, n, 3 * s, 3 * s + 1, 2 * n + 1, 17} - {0})
]


def drive(n, s, t_len, terms, *, known: bool, delay: int, seed: int):
    """Feed frames; score issued windows `delay` events late, in a shuffled order."""
    agg = SlidingWindowReward(
        n, s, t_len if known else None, w_align=W1, w_rec=W2, alignment="step"
    )
    rng = random.Random(seed)
    queue: list[Window] = []
    scored: set[tuple[int, int]] = set()
    finals: list[tuple[int, float]] = []

    def check():
        finals.extend(agg.take_final())
        final = ref_final(agg.frames, agg.ended, t_len if known else None, n, s, scored)
        released = next(m for m in itertools.count() if m not in final)  # in step order
        assert [k for k, _ in finals] == list(range(released)), (agg.frames, sorted(scored))

    def score_some(keep: int):
        rng.shuffle(queue)
        while len(queue) > keep:
            w = queue.pop()
            agg.add_terms(w, *terms[(w.start, w.stop)])
            scored.add((w.start, w.stop))
            check()

    for _ in range(t_len):
        queue += agg.add_frame()
        check()
        score_some(delay)
    queue += agg.end()
    check()
    score_some(0)
    return agg, finals


@pytest.mark.parametrize("n,s,t_len", CASES)
def test_aggregator_matches_brute_force(n, s, t_len):
    terms = random_terms(t_len, n, s, seed=n * 1000 + s * 100 + t_len)
    expect = ref_rewards(t_len, n, s, terms)
    issued = {(w.start, w.stop) for w in window_schedule(t_len, n, s)}
    assert issued == ref_windows(t_len, n, s)
    for known, delay in itertools.product((False, True), (0, 2)):
        agg, finals = drive(n, s, t_len, terms, known=known, delay=delay, seed=t_len)
        assert agg.done and agg.final_steps == t_len
        assert [k for k, _ in finals] == list(range(t_len)), "each step once, in order"
        np.testing.assert_allclose([r for _, r in finals], expect, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(agg.rewards(), expect, rtol=1e-12, atol=1e-12)


def test_n1_is_per_frame_scoring():
    """n = 1, stride 1: one window per frame, and the step's reward is that frame's reward."""
    rng = np.random.default_rng(0)
    agg = SlidingWindowReward(1, 1, w_align=W1, w_rec=W2, alignment="step")
    for k in range(6):
        (w,) = agg.add_frame()
        assert w == Window(k, k + 1)
        a, r = rng.uniform(0, 1e-3, 1), rng.normal(0, 1e-3, 1)
        agg.add_terms(w, a, r)
        (final,) = agg.take_final()
        assert final[0] == k
        assert final[1] == pytest.approx(ref_symlog(W1 * a[0]) + ref_symlog(W2 * r[0]))
    assert agg.end() == []


def test_first_frames_and_short_episodes_are_defined():
    # The first window covers frames 0..n-1 alone: step 0's reward is one window's.
    assert window_schedule(10, 4, 2)[0] == Window(0, 4)
    # An episode shorter than n is ONE short window of all its frames.
    assert window_schedule(3, 8, 4) == [Window(0, 3)]
    # A final window is forced at the end when the stride schedule misses it.
    assert window_schedule(7, 4, 2) == [Window(0, 4), Window(2, 6), Window(3, 7)]
    assert window_schedule(8, 4, 2) == [Window(0, 4), Window(2, 6), Window(4, 8)]


def test_delay_of_finality_with_and_without_a_known_length():
    """Unknown length: step k is final once the window stopping at k + n - 1 (or later) is in."""
    n, s = 4, 2
    for known in (None, 12):
        agg = SlidingWindowReward(n, s, known, alignment="step")
        final_after: dict[int, int] = {}
        for frame in range(12):
            for w in agg.add_frame():
                agg.add_terms(w, np.zeros(w.length), np.zeros(w.length))
            for k, _ in agg.take_final():
                final_after[k] = frame
        lags = [final_after[k] - k for k in final_after]
        assert max(lags) <= n + s - 2 and min(lags) >= 0
        # a known length finishes at its last frame; an unknown one waits for end()
        assert len(final_after) == 12 if known else 0 < len(final_after) < 12


BAD = [
    ((0, 1), "window size n must be at least 1"),
    ((4, 0), r"stride must be in \[1, n=4\]"),
    ((4, 5), r"stride must be in \[1, n=4\]"),
    ((4, 2, 0), "episode_length must be at least 1"),
]


@pytest.mark.parametrize("args,match", BAD)
def test_bad_parameters_are_refused(args, match):
    with pytest.raises(ValueError, match=match):
        SlidingWindowReward(*args)


def test_misuse_is_refused_with_a_reason():
    agg = SlidingWindowReward(2, 1, 2, alignment="step")
    assert agg.add_frame() == []
    (w,) = agg.add_frame()
    with pytest.raises(ValueError, match="only 2 frames"):
        agg.add_frame()
    with pytest.raises(ValueError, match="needs 2 align and rec terms"):
        agg.add_terms(w, np.zeros(3), np.zeros(3))
    agg.add_terms(w, np.zeros(2), np.zeros(2))
    with pytest.raises(ValueError, match="already scored"):
        agg.add_terms(w, np.zeros(2), np.zeros(2))
    with pytest.raises(ValueError, match="only 2 frames"):
        agg.add_frame()
    unknown = SlidingWindowReward(2, 1, alignment="step")
    unknown.add_frame()
    unknown.end()
    with pytest.raises(ValueError, match="has ended"):
        unknown.add_frame()
    early = SlidingWindowReward(2, 1, 5, alignment="step")
    early.add_frame()
    with pytest.raises(ValueError, match="ended after 1 frames but episode_length is 5"):
        early.end()


# -- the authors' alignment (the default): windows start at the reset frame o_0 ---------------


def authors_windows(steps: int, n: int, s: int) -> set[tuple[int, int]]:
    """The authors' windows over the observations o_0 .. o_T of T steps, as [start, stop):
    o_0 .. o_{n-1}, then every s observations while a whole window fits, and one forced to
    end at o_T; an episode of fewer than n observations is one window of all of them."""
    count = steps + 1
    if count <= n:
        return {(0, count)}
    return {(a, a + n) for a in range(0, count - n + 1, s)} | {(count - n, count)}


def authors_rewards(steps: int, n: int, s: int, terms) -> np.ndarray:
    """Step t: mean over the windows that contain o_{t+1} of the reward at its position."""
    out = []
    for t in range(steps):
        vals = []
        for start, stop in authors_windows(steps, n, s):
            if start <= t + 1 < stop:
                a, r = terms[(start, stop)]
                pos = t + 1 - start
                vals.append(ref_symlog(W1 * a[pos]) + ref_symlog(W2 * r[pos]))
        out.append(np.mean(vals))
    return np.array(out)


AUTHOR_CASES = [
    (n, s, steps)
    for n in (1, 2, 4, 8)
    for s in range(1, n + 1)
    for steps in sorted({1, n - 1, n, n + 1, 3 * s + 1, 2 * n + 1, 17} - {0})
]


@pytest.mark.parametrize("n,s,steps", AUTHOR_CASES)
def test_default_alignment_matches_the_authors_windows(n, s, steps):
    """Fed o_0 .. o_T, the aggregator scores the authors' windows and gives their rewards."""
    windows = authors_windows(steps, n, s)
    rng = np.random.default_rng(n * 1000 + s * 100 + steps)
    terms = {
        w: (rng.uniform(0, 1e-3, w[1] - w[0]), rng.normal(0, 1e-3, w[1] - w[0])) for w in windows
    }
    expect = authors_rewards(steps, n, s, terms)
    for known in (None, steps):
        agg = SlidingWindowReward(n, s, known, w_align=W1, w_rec=W2)
        assert agg.alignment == "reset"
        issued, finals = [], []
        for _ in range(steps + 1):  # o_0 first
            for w in agg.add_frame():
                issued.append((w.start, w.stop))
                agg.add_terms(w, *terms[(w.start, w.stop)])
            finals += agg.take_final()
        for w in agg.end():
            issued.append((w.start, w.stop))
            agg.add_terms(w, *terms[(w.start, w.stop)])
        finals += agg.take_final()
        assert set(issued) == windows and len(issued) == len(windows)
        assert agg.done and agg.final_steps == steps
        assert [k for k, _ in finals] == list(range(steps)), "each step once, in order"
        np.testing.assert_allclose([r for _, r in finals], expect, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(agg.rewards(), expect, rtol=1e-12, atol=1e-12)


def test_the_step_alignment_misses_the_authors_windows():
    """What the issue measured: n = 4, s = 2 over 150 steps, 1 of 75 windows is the same."""
    steps, n, s = 150, 4, 2
    step_aligned = {(a + 1, b + 1) for a, b in ref_windows(steps, n, s)}  # frame k is o_{k+1}
    theirs = authors_windows(steps, n, s)
    assert len(theirs) == 75 and len(step_aligned & theirs) == 1
    # n = 4, s = 1: step 0 (o_1) is covered twice in the authors' alignment, once in "step"
    assert sum(a <= 1 < b for a, b in authors_windows(10, 4, 1)) == 2


def test_reset_alignment_counts_steps_not_frames():
    agg = SlidingWindowReward(2, 1, 3)  # 3 steps: o_0 .. o_3
    for _ in range(4):
        for w in agg.add_frame():
            agg.add_terms(w, np.zeros(w.length), np.zeros(w.length))
    assert agg.ended and agg.steps == 3 and agg.rewards().shape == (3,)
    with pytest.raises(ValueError, match="only 4 frames"):
        agg.add_frame()
    with pytest.raises(ValueError, match="alignment must be one of reset, step"):
        SlidingWindowReward(2, 1, alignment="end")  # type: ignore[arg-type]


@pytest.mark.parametrize("normalization", ["direct", "symexp"])
def test_a_sessions_normalization_is_the_f_of_every_windows_terms(normalization):
    """RewardParams.normalization in a video session: step t's reward is the mean over its
    windows of f(w1 align) + f(w2 rec), f that normalisation's formula written out."""
    f = {"direct": lambda x: x, "symexp": lambda x: np.sign(x) * np.expm1(np.abs(x))}
    n, s, steps = 4, 2, 9
    windows = authors_windows(steps, n, s)
    rng = np.random.default_rng(11)
    terms = {w: (rng.uniform(0, 1e-3, w[1] - w[0]), rng.normal(0, 1e-3, w[1] - w[0]))
             for w in windows}  # fmt: skip
    expect = []
    for t in range(steps):
        vals = [f[normalization](W1 * terms[w][0][t + 1 - w[0]])
                + f[normalization](W2 * terms[w][1][t + 1 - w[0]])
                for w in windows if w[0] <= t + 1 < w[1]]  # fmt: skip
        expect.append(np.mean(vals))
    agg = SlidingWindowReward(n, s, steps, w_align=W1, w_rec=W2, normalization=normalization)
    for _ in range(steps + 1):
        for w in agg.add_frame():
            agg.add_terms(w, *terms[(w.start, w.stop)])
    for w in agg.end():
        agg.add_terms(w, *terms[(w.start, w.stop)])
    np.testing.assert_allclose(agg.rewards(), expect, rtol=1e-12, atol=1e-12)
    assert not np.allclose(expect, authors_rewards(steps, n, s, terms))  # symlog's differ
