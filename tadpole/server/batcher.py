"""Moved to `tadpole.common.batcher` (the learner shares it and must not import the server)."""

from tadpole.common.batcher import (
    BatcherClosed,
    DeadlineExpired,
    DynamicBatcher,
    QueueFull,
)

__all__ = ["BatcherClosed", "DeadlineExpired", "DynamicBatcher", "QueueFull"]
