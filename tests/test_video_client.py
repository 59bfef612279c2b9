"""The client owns video sessions: the token and TLS reach the video stream, ScoreClip and
`TadpoleVideoReward`. A real server on port 0 (mock image and video scorers), real sockets;
the self-signed certificate is made in the test with the `openssl` command."""

from __future__ import annotations

import shutil
import subprocess

import grpc
import numpy as np
import pytest

from tadpole.client import RewardClient
from tadpole.protos import video_pb2
from tadpole.video_client import VideoSession, score_clip

PROMPT = "a person walking"
TOKEN = "video-Token_7"
RESET = (
    {"alignment": "reset"}
    if "alignment" in video_pb2.ScoreClipRequest.DESCRIPTOR.fields_by_name
    else {}
)
"""ScoreClip in the authors' alignment (o_0 first), as TadpoleVideoReward streams by default.
Without the field, ScoreClip labels the same windows "step" (o_0 has its own reward): the
wrapper's rewards are then those of frames 1..T."""


@pytest.fixture(scope="module")
def cert(tmp_path_factory) -> tuple[str, str]:
    """(certificate, key): self-signed for localhost/127.0.0.1."""
    if shutil.which("openssl") is None:
        pytest.skip("needs the openssl command to make a self-signed certificate")
    folder = tmp_path_factory.mktemp("tls")
    cert, key = folder / "server.pem", folder / "server-key.pem"
    subprocess.run(
        ["openssl", "req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1"]
        + ["-nodes", "-keyout", str(key), "-out", str(cert), "-days", "1"]
        + ["-subj", "/CN=localhost", "-addext", "subjectAltName=DNS:localhost,IP:127.0.0.1"],
        check=True,
        capture_output=True,
    )
    return str(cert), str(key)


@pytest.fixture
def secure(serve, cert):
    """A server with a token and TLS, serving mock image and video rewards; its address."""
    server = serve(
        scorer="mock", video_scorer="mock", token=TOKEN, tls_cert=cert[0], tls_key=cert[1]
    )
    return f"127.0.0.1:{server.port}"


def clip(t: int = 7, side: int = 16) -> np.ndarray:
    return np.random.default_rng(1).integers(0, 256, (t, side, side, 3), dtype=np.uint8)


def test_video_session_and_score_clip_carry_the_clients_token_over_tls(secure, cert):
    frames = clip()  # o_0, then the frames after 6 steps
    with RewardClient(secure, token=TOKEN, tls=cert[0], timeout_s=30) as client:
        with client.video_session(PROMPT, 4, 2, seed=11, **RESET) as session:
            finals = [f for frame in frames for f in session.send(frame)]
            finals += session.end()
            streamed = session.rewards()
        offline = client.score_clip(frames, PROMPT, 4, 2, seed=11, **RESET)
    steps = len(frames) - 1
    assert sorted(k for k, _ in finals) == list(range(steps))  # each step once
    assert offline.seed == 11 and streamed.shape == (steps,)
    expected = offline.rewards if RESET else offline.rewards[1:]  # see RESET
    np.testing.assert_allclose(streamed, expected, rtol=1e-6)
    # The same through a session that opens its own channel from an address.
    with VideoSession(secure, PROMPT, 4, 2, seed=11, token=TOKEN, tls=cert[0], **RESET) as session:
        for frame in frames:
            session.send(frame)
        session.end()
        np.testing.assert_array_equal(session.rewards(), streamed)
    alone = score_clip(secure, frames, PROMPT, 4, 2, seed=11, token=TOKEN, tls=cert[0], **RESET)
    np.testing.assert_array_equal(alone.rewards, offline.rewards)


def test_video_calls_without_the_token_are_unauthenticated(secure, cert):
    frames = clip(3)
    with RewardClient(secure, tls=cert[0], timeout_s=10) as client:
        session = client.video_session(PROMPT, 2, 1, seed=1)
        with pytest.raises(grpc.RpcError) as e:
            session.send(frames[0], wait=True)
        session.close()
        assert e.value.code() == grpc.StatusCode.UNAUTHENTICATED
        with pytest.raises(grpc.RpcError) as e:
            client.score_clip(frames, PROMPT, 2, 1, seed=1)
        assert e.value.code() == grpc.StatusCode.UNAUTHENTICATED
    with RewardClient(secure, token="wrong-token", tls=cert[0], timeout_s=10) as client:
        with pytest.raises(grpc.RpcError) as e:
            client.score_clip(frames, PROMPT, 2, 1, seed=1)
        assert e.value.code() == grpc.StatusCode.UNAUTHENTICATED


def test_unknown_video_option_fails_in_the_client(secure, cert):
    with RewardClient(secure, token=TOKEN, tls=cert[0]) as client:
        with pytest.raises(ValueError, match="no video option 'colour'"):
            client.video_session(PROMPT, 2, 1, colour="red")


def test_video_variants_reach_the_server(secure, cert):
    """The contrastive variant with its negative prompt (in RewardParams) changes the rewards
    and the same settings stream and score offline alike."""
    if "params" not in video_pb2.VideoStart.DESCRIPTOR.fields_by_name:
        pytest.skip("this video.proto has no reward params")
    frames = clip(5)
    options = {"variant": "contrastive", "negative_prompt": "a person lying down", **RESET}
    with RewardClient(secure, token=TOKEN, tls=cert[0], timeout_s=30) as client:
        with client.video_session(PROMPT, 2, 1, seed=4, **options) as session:
            for frame in frames:
                session.send(frame)
            session.end()
            streamed = session.rewards()
        contrastive = client.score_clip(frames, PROMPT, 2, 1, seed=4, **options)
        paper = client.score_clip(frames, PROMPT, 2, 1, seed=4, **RESET)
    np.testing.assert_allclose(streamed, contrastive.rewards[-len(streamed) :], rtol=1e-6)
    assert not np.allclose(contrastive.rewards, paper.rewards)


def test_tadpole_video_reward_through_a_token_and_tls_client(secure, cert):
    """The Gymnasium video wrapper on a client with a token over TLS: every step's reward,
    equal to scoring the same frames offline."""
    gym = pytest.importorskip("gymnasium")
    from tadpole.common.seeds import video_seed
    from tadpole.gym import TadpoleVideoReward

    frames = clip(6)

    class Film(gym.Env):
        """Plays a fixed clip: render() after step k shows frame k (a stand-in for a sim)."""

        metadata = {"render_modes": ["rgb_array"]}
        render_mode = "rgb_array"
        observation_space = gym.spaces.Discrete(len(frames) + 1)
        action_space = gym.spaces.Discrete(1)

        def reset(self, *, seed=None, options=None):
            self.t = 0
            return 0, {}

        def step(self, action):
            self.t += 1
            return self.t, 1.0, False, self.t + 1 == len(frames), {}

        def render(self):
            return frames[self.t]  # o_0 at reset, o_t after step t

    with RewardClient(secure, token=TOKEN, tls=cert[0], timeout_s=30) as client:
        env = TadpoleVideoReward(Film(), PROMPT, client, n=4, stride=1, seed=5)
        env.reset()
        total, info = 0.0, {}
        for _ in frames[1:]:
            _, reward, _, truncated, info = env.step(0)
            total += float(reward)
        assert truncated
        offline = client.score_clip(frames, PROMPT, 4, 1, seed=video_seed(5, 0, 0), **RESET)
        env.close()
    expected = offline.rewards if RESET else offline.rewards[1:]  # see RESET
    np.testing.assert_allclose(info["text_rewards"], expected, rtol=1e-6)
    np.testing.assert_allclose(total, expected.sum(), rtol=1e-5)
