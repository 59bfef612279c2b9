"""`tadpole run`'s refusals: a bad count, task, prompt, variant, model or reward flag is refused
in one line (ValueError, with close matches for a misspelt name) before anything starts."""

from __future__ import annotations

from typing import TYPE_CHECKING

from tadpole.models import TOY_CARTPOLE, packaged

if TYPE_CHECKING:
    from tadpole.job.plan import RunConfig


def _close(word: str, choices: list[str], what: str) -> str:
    """`unknown task 'x'; did you mean a, b?` with the closest choices (difflib)."""
    import difflib

    near = difflib.get_close_matches(word, choices, n=4, cutoff=0.5)
    if near:
        return f"unknown {what} {word!r}; did you mean {', '.join(near)}?"
    shown = ", ".join(choices[:8]) + (f", ... ({len(choices)} in all)" if len(choices) > 8 else "")
    return f"unknown {what} {word!r}; choose from {shown}"


COUNTS = {
    "actors": 1, "envs_per_actor": 1, "reward_replicas": 1, "steps": 1, "checkpoint_every": 1,
    "episode_steps": 1, "action_repeat": 1, "video_window": 1, "render_size": 8,
}  # fmt: skip
"""Each count's least value (None, where a field allows it, means unset)."""


def check_counts(config: RunConfig) -> None:
    """Refuse a count below its least value (`--actors 0`): ValueError, one line."""
    for name, least in COUNTS.items():
        value = getattr(config, name)
        if value is not None and value < least:
            flag = "--" + name.replace("_", "-")
            raise ValueError(f"{flag} {value}: must be at least {least}")
    if config.start_timeout_s <= 0:
        raise ValueError(f"--start-timeout-s {config.start_timeout_s:g}: must be above 0")
    if config.resources and not config.ray:
        raise ValueError("--resources places processes on a Ray cluster: it needs --ray ADDRESS")


def check_config(config: RunConfig) -> None:
    """Refuse a bad count, task, prompt, variant or model before anything starts: ValueError,
    one line (with close matches for a misspelt name)."""
    from tadpole.actor.envs import check_noise_range, list_tasks

    check_counts(config)
    if config.noise_range is not None:
        check_noise_range(config.noise_range)
    from tadpole.common.defaults import VARIANTS

    tasks = list_tasks()
    if config.task not in tasks:
        raise ValueError(_close(config.task, tasks, "task"))
    if config.prompt is not None and not config.prompt.strip():
        raise ValueError("--prompt is empty: give the behaviour in words, e.g. 'a person walking'")
    if config.variant is not None and config.variant not in VARIANTS:
        raise ValueError(_close(config.variant, list(VARIANTS), "reward variant"))
    if config.negative_prompt is not None and not config.negative_prompt.strip():
        raise ValueError("--negative-prompt is empty")
    if config.variant == "contrastive" and config.negative_prompt is None:
        cartpole = config.task.startswith("cartpole")
        toy = packaged(config.model) in (None, str(TOY_CARTPOLE)) and cartpole
        if not toy or config.scorer == "mock":
            raise ValueError("--variant contrastive needs --negative-prompt (what to avoid)")
    check_reward_flags(config)
    if config.explain_videos and (config.video or config.scorer == "clip"):
        why = "--video" if config.video else "--scorer clip"
        raise ValueError(f"--explain-videos explains diffusion image rewards: not with {why}")
    if config.model is not None and config.scorer == "clip":
        from tadpole.server.clip import resolve_clip_dir

        resolve_clip_dir(config.model)  # ModelNotFoundError, one line
    elif config.model is not None and config.scorer != "mock":
        from tadpole.server.models import resolve_model_dir

        resolve_model_dir(config.model)  # ModelNotFoundError (a FileNotFoundError), one line


def check_reward_flags(c: RunConfig) -> None:
    """Refuse a contradictory normalisation pair, or a clip flag without --scorer clip."""
    if c.reward_norm != "none" and c.normalization not in (None, "direct"):
        raise ValueError(f"--reward-norm {c.reward_norm} rescales the direct-scaled reward: not "
                         f"with --normalization {c.normalization} (leave it unset)")  # fmt: skip
    given = [f"--clip-{k}" for k in ("baseline", "alpha") if getattr(c, f"clip_{k}") is not None]
    if given and c.scorer != "clip":
        raise ValueError(f"{given[0]} is VLM-RM's, for --scorer clip (not --scorer {c.scorer})")
    if c.normalization is not None and c.scorer == "clip":
        raise ValueError("--normalization is the diffusion reward's: VLM-RM's (clip) has none")
    if c.clip_alpha is not None and not 0.0 <= c.clip_alpha <= 1.0:
        raise ValueError(f"--clip-alpha {c.clip_alpha:g}: must be in [0, 1]")


def server_normalization(c: RunConfig, scorer: str) -> str | None:
    """The server's --normalization: the one asked for, else direct under --reward-norm (the
    empirical normalisations act on the direct-scaled reward); None: the server's default."""
    if c.normalization or c.reward_norm == "none" or scorer == "clip":
        return c.normalization
    return "direct"
