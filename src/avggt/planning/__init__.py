"""Plan a run before it starts: FLOPs, peak memory and time for any frame count and sigma.

The model runs a few forwards per setting at small frame counts on fake tensors
(``FakeTensorMode``), and larger counts are read off their fits (:mod:`.fit`): every shape,
FLOP and allocation is that of a real run, but no weight or activation is allocated, so
VGGT-1B at 5,000 frames is planned in seconds on a laptop. FLOPs come from
``FlopCounterMode``'s formulas; memory from :class:`avggt.bench.PeakMemory` (the weights, plus the
most bytes alive at once during the forward, input images and outputs included, plus a
fixed allowance for the CUDA context); time from the FLOPs at a fraction of the card's
peak throughput. Every row, the original model's included, is planned with the same
memory mode (the original as ``patch_model(sigma=1, t_early=0)``, the same maths), and a
GPU target is traced under CUDA autocast's dtype rules (:class:`CudaAutocast`), which this
CPU-only build of torch can only emulate.
"""

from __future__ import annotations

from .autocast import CudaAutocast, autocast_rules
from .fake import PositionBound, build_fake, planned_model
from .plan import frames_that_fit, plan
from .targets import CUDA_OVERHEAD_GB, EFFICIENCY, GPU, GPUS, parse_size
from .trace import CountingStore, PhasePeaks, forward_cost

__all__ = [
    "CUDA_OVERHEAD_GB", "CountingStore", "CudaAutocast", "EFFICIENCY", "GPU", "GPUS", "PhasePeaks", "PositionBound",
    "autocast_rules", "build_fake", "forward_cost", "frames_that_fit", "parse_size", "plan", "planned_model",
]
