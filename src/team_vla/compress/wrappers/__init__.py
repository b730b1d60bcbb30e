"""Compressors that wrap other compressors, every hook handed through to the method inside.

* :class:`~team_vla.compress.wrappers.rows.RowwiseCompressor`: one batched forward, one
  compressor per row (per-episode state survives batching: ``serve`` batches episodes).
* :class:`~team_vla.compress.wrappers.kept_trace.KeptSetRecorder` / ``trace_kept``: the
  visual tokens any method keeps at each of its pruning points (``viz`` draws them).

Neither changes what the wrapped method computes.
"""
