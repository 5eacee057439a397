"""Memory modes: where a forward keeps what it holds, and in what pieces it computes it.

The mode names are in :mod:`avggt.modes`. Here, in layers:

- :mod:`.devices`, :mod:`.chunks`, :mod:`.offers`: which device a module is on, running a
  module on pieces of its rows, and the offers a trunk loop makes to its blocks;
- :mod:`.storage`: where a mode keeps what the heads read (device, pinned host memory
  with a side stream and an event, bfloat16): one :class:`~.storage.Store` a place;
- :mod:`.fallback`: the one rule for when a mode runs as upstream's (training, gradients);
- :mod:`.pieces`: the chunked pieces swapped into a model by class;
- :mod:`.plan`: :class:`~.plan.MemoryPlan`, the base of each family's plan (in its
  folder under :mod:`avggt.adapters`).

What each mode computes: ``"chunked"`` runs every trunk block in pieces (frame layout: the
whole block a chunk of frames at a time; global layout: the MLP half a chunk of tokens at
a time, added in place, and a patched attention's q / k / v a chunk of tokens at a time),
each block writing over its input where the trunk's loop runs here (:mod:`avggt.trunk`),
and the per-frame modules a chunk of frames at a time; where a model reads its images so,
:func:`avggt.inference.predict` leaves them in host memory. Exact: the same operations on
the same rows (matrix products over fewer rows may sum in another order, so outputs agree
to float rounding). ``"offload"`` keeps what the heads read in host memory; ``"bf16"``
in bfloat16 (lossy: about 2e-3 of the output scale). Measurements: docs/memory.md.
"""
