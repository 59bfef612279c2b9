"""The episode codec (tadpole.common.episodes): round trips, validation errors, hostile bytes."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import msgpack
import numpy as np
import pytest

from tadpole.common.episodes import (
    MAX_STEPS,
    Episode,
    EpisodeError,
    decode_episode,
    encode_episode,
    validate,
)

ARRAYS = ["obs", "action", "reward", "text_reward", "gt_reward", "success", "view_rewards"]


def make_episode(steps: int = 5, obs_dim: int = 3, action_dim: int = 2, views: int = 2, **kw):
    rng = np.random.default_rng(steps)
    f32 = np.float32
    fields: dict[str, Any] = dict(
        actor_id="actor-7",
        episode=42,
        task="humanoid-stand",
        prompt="a person standing",
        obs=rng.normal(size=(steps + 1, obs_dim)).astype(f32),
        action=rng.uniform(-1, 1, (steps, action_dim)).astype(f32),
        reward=rng.normal(size=steps).astype(f32),
        text_reward=rng.normal(size=steps).astype(f32),
        gt_reward=rng.uniform(0, 1, steps).astype(f32),
        success=rng.uniform(size=steps) > 0.5,
        view_rewards=rng.normal(size=(steps, views)).astype(f32),
        eval=True,
        seed=123,
        env_index=3,
        extra={"random_steps": 2.0, "score_s": 0.125},
    )
    fields.update(kw)
    return Episode(**fields)


def document(ep: Episode | None = None) -> dict[str, Any]:
    """The msgpack map of an episode, to damage."""
    return msgpack.unpackb(encode_episode(ep or make_episode()), raw=False)


def pack(doc: Any) -> bytes:
    return msgpack.packb(doc, use_bin_type=True)


def assert_same(a: Episode, b: Episode) -> None:
    for name in ARRAYS:
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and x.shape == y.shape, name
        np.testing.assert_array_equal(x, y, err_msg=name)
    for name in ("actor_id", "episode", "task", "prompt", "eval", "seed", "env_index", "extra"):
        assert getattr(a, name) == getattr(b, name), name


# --- round trips -----------------------------------------------------------------------------


def test_round_trip_keeps_every_field_exactly():
    ep = make_episode()
    data = encode_episode(ep)
    back = decode_episode(data)
    assert_same(ep, back)
    assert back.steps == 5 and back.gt_return == pytest.approx(float(ep.gt_reward.sum()))
    assert back.text_return == pytest.approx(float(ep.text_reward.sum()))
    assert encode_episode(back) == data  # canonical: same episode, same bytes


@pytest.mark.parametrize("steps,obs_dim,views", [(1, 1, 1), (150, 67, 3), (MAX_STEPS, 2, 1)])
def test_round_trip_at_edge_sizes(steps, obs_dim, views):
    ep = make_episode(steps=steps, obs_dim=obs_dim, views=views, eval=False, extra={})
    assert_same(ep, decode_episode(encode_episode(ep)))


def test_decoded_arrays_are_native_writable_and_do_not_alias_the_bytes():
    data = bytearray(encode_episode(make_episode()))
    back = decode_episode(bytes(data))
    for name in ARRAYS:
        a = getattr(back, name)
        assert a.flags.writeable and a.dtype.isnative, name
    back.obs[0, 0] = 99.0  # must not touch anything shared
    assert decode_episode(bytes(data)).obs[0, 0] != 99.0


def test_byte_order_on_the_wire_is_little_endian():
    ep = make_episode(steps=1, obs_dim=1)
    doc = document(ep)
    assert doc["obs"]["data"] == ep.obs.astype("<f4").tobytes()
    assert doc["success"]["data"] == ep.success.astype(np.uint8).tobytes()


# --- constructing an Episode ------------------------------------------------------------------


def _swap(name: str, value: Any) -> Callable[[], Episode]:
    return lambda: make_episode(**{name: value})


f32 = np.float32


@pytest.mark.parametrize(
    "build,message",
    [
        (_swap("obs", np.zeros((6, 3))), r"obs must be a 2-d float32 array, got float64\[6, 3\]"),
        (_swap("obs", np.zeros((6, 3), ">f4")), r"obs must be a 2-d float32 array, got >f4"),
        (_swap("reward", np.zeros((5, 1), f32)), r"reward must be a 1-d float32 array"),
        (_swap("success", np.zeros(5, f32)), r"success must be a 1-d bool array, got float32"),
        (_swap("action", [[0.0, 0.0]] * 5), r"action must be a 2-d float32 array, got list"),
        (_swap("view_rewards", np.zeros(5, f32)), r"view_rewards must be a 2-d float32 array"),
        (lambda: make_episode(steps=0), r"an episode has 1\.\.100000 steps, got 0"),
        (
            lambda: make_episode(steps=MAX_STEPS + 1, obs_dim=1, action_dim=1, views=1),
            r"an episode has 1\.\.100000 steps, got 100001",
        ),
        (_swap("obs", np.zeros((5, 3), f32)), r"obs must have T\+1 = 6 rows for 5 actions, got 5"),
        (_swap("reward", np.zeros(4, f32)), r"reward must have 5 rows, got 4"),
        (_swap("text_reward", np.zeros(6, f32)), r"text_reward must have 5 rows, got 6"),
        (_swap("gt_reward", np.zeros(1, f32)), r"gt_reward must have 5 rows, got 1"),
        (_swap("success", np.zeros(3, bool)), r"success must have 5 rows, got 3"),
        (_swap("view_rewards", np.zeros((2, 2), f32)), r"view_rewards must have 5 rows, got 2"),
        (_swap("episode", -1), r"non-empty actor_id and a non-negative number"),
        (_swap("actor_id", ""), r"non-empty actor_id and a non-negative number"),
    ],
)
def test_constructor_refuses_inconsistent_episodes(build, message):
    with pytest.raises(EpisodeError, match=message):
        build()


def test_validate_is_what_the_constructor_runs():
    ep = make_episode()
    validate(ep)
    object.__setattr__(ep, "reward", np.zeros(2, f32))  # frozen, but not immutable
    with pytest.raises(EpisodeError, match="reward must have 5 rows, got 2"):
        validate(ep)


# --- decoding bad documents -------------------------------------------------------------------


def _edit(change: Callable[[dict[str, Any]], None]) -> bytes:
    doc = document()
    change(doc)
    return pack(doc)


def _set(*path_and_value: Any) -> Callable[[dict[str, Any]], None]:
    *path, value = path_and_value

    def change(doc: dict[str, Any]) -> None:
        for key in path[:-1]:
            doc = doc[key]
        doc[path[-1]] = value

    return change


def _delete(key: str) -> Callable[[dict[str, Any]], None]:
    return lambda doc: doc.pop(key)


BAD_DOCUMENTS = {
    "not a map": (pack([1, 2, 3]), r"an episode document must be a msgpack map"),
    "no version": (_edit(_delete("v")), r"unsupported episode schema version None"),
    "future version": (_edit(_set("v", 2)), r"unsupported episode schema version 2"),
    "missing key": (_edit(_delete("task")), r"missing \['task'\], unknown \[\]"),
    "unknown key": (_edit(_set("zzz", 1)), r"missing \[\], unknown \['zzz'\]"),
    "episode as str": (_edit(_set("episode", "1")), r"episode must be int, got str"),
    "episode as bool": (_edit(_set("episode", True)), r"episode must be int, got bool"),
    "seed as float": (_edit(_set("seed", 1.0)), r"seed must be int, got float"),
    "eval as int": (_edit(_set("eval", 1)), r"eval must be bool, got int"),
    "actor_id as bytes": (_edit(_set("actor_id", b"a")), r"actor_id must be str, got bytes"),
    "prompt as None": (_edit(_set("prompt", None)), r"prompt must be str, got NoneType"),
    "negative episode": (_edit(_set("episode", -3)), r"non-negative number"),
    "empty actor id": (_edit(_set("actor_id", "")), r"non-empty actor_id"),
    "array as list": (_edit(_set("obs", [1.0])), r"obs: expected a map with dtype, shape and data"),
    "array missing data": (
        _edit(lambda d: d["reward"].pop("data")),
        r"reward: expected a map with dtype, shape and data",
    ),
    "array extra key": (
        _edit(_set("reward", "order", "C")),
        r"reward: expected a map with dtype, shape and data",
    ),
    "wrong dtype": (_edit(_set("obs", "dtype", "float64")), r"obs: dtype must be float32"),
    "bool as uint8": (_edit(_set("success", "dtype", "uint8")), r"success: dtype must be bool"),
    "shape not a list": (_edit(_set("obs", "shape", 18)), r"obs: shape must be 2 non-negative"),
    "shape of wrong rank": (
        _edit(_set("obs", "shape", [18])),
        r"obs: shape must be 2 non-negative ints, got \[18\]",
    ),
    "negative dimension": (
        _edit(_set("obs", "shape", [-6, -3])),
        r"obs: shape must be 2 non-negative ints",
    ),
    "float dimension": (_edit(_set("obs", "shape", [6.0, 3])), r"obs: shape must be 2"),
    "huge dimension": (
        _edit(_set("obs", "shape", [2**40, 1])),
        r"obs: shape must be 2 non-negative ints",
    ),
    "data as str": (
        _edit(_set("reward", "data", "abcd" * 5)),
        r"reward: data length does not match shape \[5\] of float32",
    ),
    "short data": (
        _edit(_set("reward", "data", b"\x00" * 19)),
        r"reward: data length does not match shape \[5\]",
    ),
    "shape and data disagree": (
        _edit(_set("obs", "shape", [9, 3])),
        r"obs: data length does not match shape \[9, 3\]",
    ),
    "consistent arrays, inconsistent episode": (
        _edit(lambda d: d.update(obs={"dtype": "float32", "shape": [2, 3], "data": bytes(24)})),
        r"obs must have T\+1 = 6 rows for 5 actions, got 2",
    ),
    "extra as list": (_edit(_set("extra", [1.0])), r"extra must map strings to floats"),
    "extra int value": (_edit(_set("extra", {"a": 1})), r"extra must map strings to floats"),
    "extra nested": (_edit(_set("extra", {"a": {"b": 1.0}})), r"extra must map strings"),
}


@pytest.mark.parametrize("data,message", BAD_DOCUMENTS.values(), ids=BAD_DOCUMENTS.keys())
def test_every_bad_document_gets_its_one_line_reason(data, message):
    with pytest.raises(EpisodeError, match=message) as err:
        decode_episode(data)
    assert "\n" not in str(err.value)


MALFORMED = {
    "empty": b"",
    "reserved byte": b"\xc1",
    "truncated": encode_episode(make_episode())[:-1],
    "trailing bytes": encode_episode(make_episode()) + b"\x00",
    "integer map key": _edit(_set(1, 2)),
    "ext type": _edit(_set("task", msgpack.ExtType(1, b"abc"))),
    "timestamp": _edit(_set("task", msgpack.Timestamp(1, 0))),
    "long string": _edit(_set("prompt", "x" * 70_000)),
    "long array": _edit(_set("obs", "shape", list(range(17)))),
    "big map": _edit(_set("extra", {str(i): 1.0 for i in range(65)})),
    "deep nesting": b"\x91" * 100_000 + b"\x00",
    "bin32 claiming 4 GiB": b"\x81\xa1v\xc6\xff\xff\xff\xff",
    "array32 claiming 4G items": b"\xdd\xff\xff\xff\xff",
    "map32 claiming 4G pairs": b"\xdf\xff\xff\xff\xff",
}


@pytest.mark.parametrize("data", MALFORMED.values(), ids=MALFORMED.keys())
def test_malformed_msgpack_is_refused_quickly(data):
    started = time.perf_counter()
    with pytest.raises(EpisodeError, match="not a msgpack episode document") as err:
        decode_episode(data)
    assert time.perf_counter() - started < 1.0
    assert "\n" not in str(err.value)


def test_oversized_input_is_refused_before_parsing():
    data = encode_episode(make_episode())
    with pytest.raises(EpisodeError, match=f"episode of {len(data)} bytes exceeds the 100-byte"):
        decode_episode(data, max_bytes=100)
    assert decode_episode(data, max_bytes=len(data)).episode == 42


# --- hostile bytes: only EpisodeError, never another exception, never a bad Episode -----------


def _decode_or_refuse(data: bytes) -> Episode | None:
    """decode_episode, where refusing with EpisodeError is fine and anything else fails."""
    try:
        ep = decode_episode(data)
    except EpisodeError as e:
        assert "\n" not in str(e)
        return None
    validate(ep)
    assert_same(ep, decode_episode(encode_episode(ep)))  # whatever passes re-encodes
    return ep


def test_random_bytes_are_refused():
    rng = np.random.default_rng(0)
    for _ in range(2000):
        data = rng.integers(0, 256, int(rng.integers(0, 300)), dtype=np.uint8).tobytes()
        assert _decode_or_refuse(data) is None


def test_every_prefix_of_an_episode_is_refused():
    data = encode_episode(make_episode(steps=2, obs_dim=2, action_dim=1, views=1))
    for end in range(len(data)):
        assert _decode_or_refuse(data[:end]) is None


def test_flipped_bytes_are_refused_or_decode_to_a_valid_episode():
    data = encode_episode(make_episode(steps=2, obs_dim=2, action_dim=1, views=1))
    accepted = 0
    for i in range(len(data)):
        for flip in (0x01, 0x80, 0xFF):
            damaged = bytearray(data)
            damaged[i] ^= flip
            accepted += _decode_or_refuse(bytes(damaged)) is not None
    assert 0 < accepted < 3 * len(data)  # payload bytes can change; structure bytes cannot


def test_random_documents_with_the_right_keys_are_refused_or_valid():
    """Structurally plausible documents with random field values."""
    rng = np.random.default_rng(1)
    choices: list[Any] = [None, True, 0, -1, 2**63, 1.5, "", "x", b"", b"\x00" * 8, [], {}, [1]]
    base = document(make_episode(steps=2, obs_dim=2, action_dim=1, views=1))
    for _ in range(1500):
        doc = msgpack.unpackb(pack(base), raw=False)
        key = list(doc)[int(rng.integers(len(doc)))]
        value = choices[int(rng.integers(len(choices)))]
        if isinstance(doc[key], dict) and doc[key] and rng.uniform() < 0.7:
            inner = list(doc[key])[int(rng.integers(len(doc[key])))]
            doc[key][inner] = value
        else:
            doc[key] = value
        _decode_or_refuse(pack(doc))


# --- gaps: what the codec lets through today (see the actor worker's report) ------------------


def test_non_finite_values_are_refused():
    with pytest.raises(EpisodeError):
        make_episode(reward=np.array([np.nan, 0, 0, 0, 0], f32))


def test_bool_bytes_other_than_0_and_1_are_refused_or_normalised():
    data = _edit(_set("success", "data", bytes([2, 0, 255, 1, 0])))
    try:
        ep = decode_episode(data)
    except EpisodeError:
        return
    assert ep.success.view(np.uint8).max() <= 1 and encode_episode(ep) != data


def test_an_episode_that_cannot_round_trip_cannot_be_built():
    with pytest.raises(EpisodeError):
        make_episode(episode=True)  # encodes as a msgpack bool, which decode refuses


# --- one record format on disk (issue #21 item 4) ------------------------------------------


@pytest.mark.parametrize("writer", ["actor --output", "learner log"])
def test_one_record_format_and_one_reader_for_both_files(tmp_path, writer):
    """The actor's --output file and the learner's log hold the same checksummed records:
    either is read by `read_episodes` and by `EpisodeLog`."""
    from dataclasses import replace

    from tadpole.actor.sinks import ActorStats, EpisodeFile
    from tadpole.common.episodes import read_episodes
    from tadpole.learner.episode_log import EpisodeLog

    path = tmp_path / "episodes"
    eps = [replace(make_episode(), actor_id="a", episode=i) for i in range(3)]
    if writer == "actor --output":
        sink = EpisodeFile(path, ActorStats())
        for ep in eps:
            sink.put(ep)
        sink.flush(1.0)
    else:
        log = EpisodeLog(path)
        for ep in eps:
            log.append(ep)
        log.close()
    for back in (list(read_episodes(path)), list(EpisodeLog(path, readonly=True))):
        assert len(back) == 3
        for a, b in zip(eps, back, strict=True):
            assert_same(a, b)
    data = path.read_bytes()
    torn = tmp_path / "torn"
    torn.write_bytes(data[:-10])
    with pytest.raises(EpisodeError, match="cut short"):
        list(read_episodes(torn))
    assert len(list(read_episodes(torn, torn_ok=True))) == 2  # a reader of a file in writing
    damaged = bytearray(data)
    damaged[20] ^= 0xFF  # inside the first record's payload
    (tmp_path / "damaged").write_bytes(bytes(damaged))
    with pytest.raises(EpisodeError, match="record 0: record at byte 0 fails its checksum"):
        list(read_episodes(tmp_path / "damaged"))
