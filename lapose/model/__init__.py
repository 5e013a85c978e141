"""The LaPose network (torch): config, streams, heads, decoding, checkpoints, inference."""
