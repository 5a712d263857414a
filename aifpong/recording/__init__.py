"""Recordings of the bus and the tools that read them.

- ``files``: the MCAP files themselves (their layout, the writer, the readers);
- ``record``: `aifpong record`, `aifpong replay` and `aifpong info`;
- ``report``: `aifpong report`, figures of a recording and an index.html;
- ``video``: `aifpong video`, the camera frames with the beliefs drawn on;
- ``foxglove`` and its pure core ``foxglove_convert``: `aifpong export --foxglove`,
  `record --foxglove` and `aifpong foxglove` (the live bus for Foxglove).

The package imports none of them: each is loaded when a command or a caller names it.
"""
