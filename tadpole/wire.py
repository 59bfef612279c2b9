"""Moved to `tadpole.common.wire` (the frame codec every client and server shares)."""

from tadpole.common.wire import WireError, as_frame_batch, decode_frames, encode_frames

__all__ = ["WireError", "as_frame_batch", "decode_frames", "encode_frames"]
