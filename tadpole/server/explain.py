"""Explain: what a frame's reward compares, served by the gRPC `Explain` method and the HTTP
`POST /v1/explain` route through the same validation, batcher and limits as scoring.

A request (reward.proto's `ExplainRequest`) names frames, a prompt and noise levels. Each frame
at each noise level becomes one explained `ScoreJob` (one frame, one draw, `explain=True`,
noise range [t, t + 1)), queued on the scoring batcher like any Score part, so it shares model
calls with other requests. The scorer returns, beside the frame's reward, its `Explanation`:
the noised input, the denoised predictions with and without the prompt, and their per-pixel
difference (`tadpole.server.scorer.Explanation`), made with the helpers here that the mock and
diffusion scorers share (`predicted_x0`, `explain_draws`, `attach_explanations`).

Bounds: at most `MAX_EXPLAIN_CELLS` frames x noise levels per request, and the answer must fit
the server's message limit (each cell carries 3 R x R images and an R x R float map). A scorer
without denoised predictions (clip) is refused with FAILED_PRECONDITION (`Unsupported`).
"""

from __future__ import annotations

from collections.abc import Sequence
from concurrent import futures
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from tadpole.common.status import InvalidRequest, Unsupported
from tadpole.protos import reward_pb2
from tadpole.server.requests import reward_values
from tadpole.server.scorer import Explanation, FrameTerms, ScoreJob

if TYPE_CHECKING:
    from tadpole.server.service import ScoringCore

MAX_EXPLAIN_CELLS = 16
"""Frames x noise levels one Explain request may ask for."""

SYNTHETIC_NOTE = (
    "synthetic: the mock scorer has no model; its 'predictions' are its pooled 8x8 fake "
    "latents, enlarged, not what a diffusion model denoised"
)


# --- the math the scorers share -----------------------------------------------------------


def predicted_x0(x_t: torch.Tensor, eps: torch.Tensor, alpha_bar: torch.Tensor) -> torch.Tensor:
    """The denoised prediction (B, C, h, w): x0 = (x_t - sqrt(1 - a) eps) / sqrt(a), a (B,)."""
    a = alpha_bar.to(x_t.dtype).reshape(-1, *([1] * (x_t.dim() - 1)))  # (B, 1, 1, 1)
    return (x_t - (1.0 - a).sqrt() * eps) / a.sqrt()


def explain_draws(jobs: Sequence[ScoreJob]) -> torch.Tensor:
    """Indices (D,) into the flat draws of the draws of explained jobs (one per frame)."""
    index, start = [], 0
    for job in jobs:
        if job.explain:
            index.append(torch.arange(start, start + job.draws))
        start += job.draws
    return torch.cat(index) if index else torch.zeros(0, dtype=torch.int64)


def attach_explanations(
    jobs: Sequence[ScoreJob],
    terms: list[FrameTerms],
    noised: torch.Tensor,
    cond: torch.Tensor,
    uncond: torch.Tensor,
    *,
    synthetic: bool = False,
) -> list[FrameTerms]:
    """Each explained job's terms with its `Explanation`; pixels (D, 3, R, R) in [-1, 1] are the
    explained draws in job order (`explain_draws`)."""

    def image(x: torch.Tensor) -> np.ndarray:  # (D, 3, R, R) [-1, 1] -> (D, R, R, 3) uint8
        x = ((x.float().clamp(-1, 1) + 1) * 127.5).round()
        return x.permute(0, 2, 3, 1).to(torch.uint8).cpu().numpy()

    c, u = cond.float().clamp(-1, 1), uncond.float().clamp(-1, 1)  # as the images show them
    diff = ((c - u).abs().mean(dim=1) / 2).cpu().numpy()  # (D, R, R) in [0, 1]
    pics = [image(noised), image(cond), image(uncond)]
    out, start = [], 0
    for job, t in zip(jobs, terms, strict=True):
        if not job.explain:
            out.append(t)
            continue
        cut = slice(start, start + job.n)
        start += job.n
        x_t_px, cond_px, uncond_px = (p[cut] for p in pics)
        explanation = Explanation(
            x_t_px, cond_px, uncond_px, diff[cut].astype(np.float32), synthetic
        )
        out.append(replace(t, explanation=explanation))
    return out


# --- the request -------------------------------------------------------------------------


def cell_bytes(resolution: int) -> int:
    """Wire bytes of one explanation: three R x R RGB images, an R x R float32 map, fields."""
    return 3 * 3 * resolution * resolution + 4 * resolution * resolution + 64


@dataclass(frozen=True)
class ExplainPlan:
    """A validated Explain request: its frames' job and one explained job per cell."""

    job: ScoreJob
    """The whole request as one (unexplained) job: frames, prompt, seeds, reward parameters."""
    levels: tuple[int, ...]
    """The noise levels asked for; () means one per frame, drawn from its seed."""
    cells: list[ScoreJob]
    """One per frame and level, frame-major."""


def plan_explain(core: ScoringCore, request: reward_pb2.ExplainRequest) -> ExplainPlan:
    """Validate an ExplainRequest against the core's scorer and limits (one place, before work).

    Raises Unsupported for a scorer that cannot explain, InvalidRequest for bad input.
    """
    kind = core.scorer.info.kind
    if not getattr(core.scorer, "explains", False):
        raise Unsupported(
            f"the {kind} scorer cannot explain: its reward compares no denoised predictions "
            "(explain needs a diffusion or mock scorer)"
        )
    # the params message read as ScoreRequest's (its older fields unset): one reader for both
    reward = reward_values(reward_pb2.ScoreRequest(params=request.params))
    if reward["noise_range"] is not None:
        raise InvalidRequest("params.noise_range is not used by Explain: send noise_levels")
    if reward["noise_samples"] not in (0, 1):
        raise InvalidRequest(
            f"params.noise_samples must be 0 or 1 for Explain (one draw per explanation), "
            f"got {reward['noise_samples']}"
        )
    job = core.parse(
        prompt=request.prompt,
        frames=request.frames,
        shape=list(request.shape),
        seeds=list(request.seeds),
        timestep_seeds=(),
        **{**reward, "noise_samples": 1},
    )
    levels = tuple(int(t) for t in request.noise_levels)
    top = core.scorer.info.num_train_timesteps
    for t in levels:
        if not 0 <= t < top:
            raise InvalidRequest(f"noise level {t} is not in [0, {top})")
    if len(set(levels)) != len(levels):
        raise InvalidRequest(f"noise_levels {list(levels)} repeat a level")
    count = job.n * max(1, len(levels))
    if count > MAX_EXPLAIN_CELLS:
        raise InvalidRequest(
            f"{job.n} frames x {max(1, len(levels))} noise levels = {count} explanations; "
            f"the limit is {MAX_EXPLAIN_CELLS} per request"
        )
    size = count * cell_bytes(core.scorer.info.resolution) + 4096
    limit = core.config.max_message_bytes
    if size > limit:
        raise InvalidRequest(
            f"the answer would be {size} bytes, over this server's {limit}-byte message "
            "limit: ask for fewer frames or noise levels"
        )
    cells = [
        replace(
            job,
            frames=None if job.frames is None else job.frames[i : i + 1],
            seeds=job.seeds[i : i + 1],
            noise_range=job.noise_range if t is None else (t, t + 1),
            explain=True,
        )
        for i in range(job.n)
        for t in (levels or (None,))
    ]
    return ExplainPlan(job, levels, cells)


def submit_explain(
    core: ScoringCore, plan: ExplainPlan, deadline: float | None
) -> futures.Future[list[FrameTerms]]:
    """Queue every cell on the scoring batcher; one future for all (cancel: drops the rest).

    Raises what `ScoringCore.submit` raises (QueueFull, BatcherClosed) for a cell that cannot
    be queued, after cancelling the cells queued before it.
    """
    parts: list[futures.Future[FrameTerms]] = []
    try:
        for cell in plan.cells:
            parts.append(core.submit(cell, deadline))
    except BaseException:
        for part in parts:
            part.cancel()
        raise
    return _gather(parts)


def _gather(parts: Sequence[futures.Future[FrameTerms]]) -> futures.Future[list[FrameTerms]]:
    """A future of every part's result, in order: failed by the first failure, and
    cancelling it cancels the parts not yet done."""
    whole: futures.Future[list[FrameTerms]] = futures.Future()
    left = [len(parts)]

    def done(part: futures.Future[FrameTerms]) -> None:
        if whole.done():
            return
        if part.cancelled():
            whole.cancel()
            return
        error = part.exception()
        if error is not None:
            if whole.set_running_or_notify_cancel():
                whole.set_exception(error)
            return
        left[0] -= 1
        if left[0] == 0 and whole.set_running_or_notify_cancel():
            whole.set_result([p.result() for p in parts])

    def cancelled(f: futures.Future[Any]) -> None:
        if f.cancelled():
            for p in parts:
                p.cancel()

    whole.add_done_callback(cancelled)
    for part in parts:
        part.add_done_callback(done)
    return whole


def explain_response(
    core: ScoringCore, plan: ExplainPlan, terms: Sequence[FrameTerms]
) -> reward_pb2.ExplainResponse:
    """The ExplainResponse of a plan's computed cells."""
    out = []
    per = max(1, len(plan.levels))
    synthetic = False
    for k, t in enumerate(terms):
        e = t.explanation
        if e is None:  # a scorer that says it explains must
            raise RuntimeError("the scorer returned no explanation")
        synthetic = synthetic or e.synthetic
        out.append(
            reward_pb2.Explanation(
                frame=k // per,
                noise_level=int(t.timesteps[0]),
                seed=int(plan.cells[k].seeds[0]),
                reward=float(t.reward[0]),
                align=float(t.align[0]),
                rec=float(t.rec[0]),
                noised=e.noised[0].tobytes(),
                cond=e.cond[0].tobytes(),
                uncond=e.uncond[0].tobytes(),
                difference=e.difference[0].astype("<f4").tobytes(),
            )
        )
    return reward_pb2.ExplainResponse(
        resolution=core.scorer.info.resolution,
        explanations=out,
        synthetic=synthetic,
        note=SYNTHETIC_NOTE if synthetic else "",
    )


def explain_call(
    core: ScoringCore, request: reward_pb2.ExplainRequest, deadline: float | None
) -> tuple[ExplainPlan, futures.Future[list[FrameTerms]]]:
    """Validate and queue a request (what both protocol shells call)."""
    plan = plan_explain(core, request)
    return plan, submit_explain(core, plan, deadline)


def grpc_explain(
    core: ScoringCore, request: reward_pb2.ExplainRequest, context: Any, admission: Any
) -> reward_pb2.ExplainResponse:
    """The gRPC Explain method: the request's bytes held in the shared admission budget while
    it runs, errors through the shared status table."""
    from tadpole.common.status import Overloaded, abort, deadline_of, time_left

    nbytes = len(request.frames)
    refused = admission.try_bytes(nbytes)
    if refused is not None:
        abort(context, Overloaded(refused), "explaining")
    try:
        deadline = deadline_of(context)
        try:
            plan, future = explain_call(core, request, deadline)
        except Exception as e:  # InvalidRequest, Unsupported, QueueFull, BatcherClosed
            abort(context, e, "explaining")
        context.add_callback(future.cancel)  # client gone: drop the cells not yet computed
        try:
            terms = future.result(timeout=time_left(deadline))
        except Exception as e:
            abort(context, e, "explaining")
        return explain_response(core, plan, terms)
    finally:
        admission.release_bytes(nbytes)


def decode_explanation(e: reward_pb2.Explanation, resolution: int) -> dict[str, np.ndarray]:
    """One wire Explanation's images as arrays: noised, cond, uncond (R, R, 3) uint8 and
    difference (R, R) float32."""
    r = resolution
    out: dict[str, np.ndarray] = {
        k: np.frombuffer(getattr(e, k), np.uint8).reshape(r, r, 3)
        for k in ("noised", "cond", "uncond")
    }
    out["difference"] = np.frombuffer(e.difference, "<f4").reshape(r, r).astype(np.float32)
    return out
