"""Models shipped with the package: the toy cartpole diffusion model (`toy-cartpole/`).

A shipped model is reachable by its name wherever a model is taken (`--model toy-cartpole`,
`resolve_model_dir("toy-cartpole")`), from a wheel install as from a clone. Light to import:
no torch.
"""

from __future__ import annotations

from pathlib import Path

TOY_CARTPOLE = Path(__file__).resolve().parent / "toy-cartpole"
"""The toy cartpole text-to-image model's folder, inside the installed package."""

TOY_PROMPT, TOY_NEGATIVE_PROMPT = "a pole pointing up", "a pole hanging down"
"""The toy model's prompt for the cartpole task, and the negative prompt of its contrastive
reward (the variant that ranks its frames and policies in their true order)."""

PACKAGED: dict[str, Path] = {"toy-cartpole": TOY_CARTPOLE}
"""Each shipped model's name and folder."""


def packaged(model: str | None) -> str | None:
    """`model` with a shipped model's name (`toy-cartpole`) replaced by its folder; anything
    else (a folder, a Hub id, None) as given. A folder of that name in the working directory
    is still that folder."""
    if model in PACKAGED and not Path(model).exists():
        return str(PACKAGED[model])
    return model


def is_toy(model: str | None) -> bool:
    """Whether `model` (a name or a folder) is the shipped toy cartpole model."""
    found = packaged(model)
    return found is not None and Path(found).resolve() == TOY_CARTPOLE


def default_variant(model: str | None) -> tuple[str, str | None]:
    """The reward variant and negative prompt a model is served with when none is asked for:
    the toy model's contrastive reward against "a pole hanging down" (its paper variant
    carries little signal: `docs/toy-model.md`), the paper's formula for any other model."""
    if is_toy(model):
        return "contrastive", TOY_NEGATIVE_PROMPT
    return "paper", None


def _words(text: str) -> list[str]:
    return [w.strip(".,;:!?'\"()").lower() for w in text.split() if w.strip(".,;:!?'\"()")]


def unseen_words(model: str | None, *prompts: str | None) -> list[str]:
    """The words of `prompts` that the toy model never saw in its training captions (a
    misspelling, or a pose it has no caption for), in order; [] for any other model, whose
    vocabulary is not known here."""
    if not is_toy(model):
        return []
    from tadpole.toy.captions import vocabulary

    known = {w for caption in vocabulary() for w in _words(caption)}
    out: list[str] = []
    for prompt in prompts:
        for word in _words(prompt or ""):
            if word not in known and word not in out:
                out.append(word)
    return out


def prompt_note(model: str | None, *prompts: str | None) -> str | None:
    """One line warning that the toy model never saw some of the prompts' words, or None."""
    unseen = unseen_words(model, *prompts)
    if not unseen:
        return None
    from tadpole.toy.captions import vocabulary

    known = sorted({w for caption in vocabulary() for w in _words(caption)})
    return (
        f"note: the toy model never saw {', '.join(map(repr, unseen))} in its captions, so its "
        f"reward for this prompt may mean little; its words: {' '.join(known)}"
    )
