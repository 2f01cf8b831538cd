"""torchhand: real-time 26-DOF hand tracking from one depth camera on the CPU, in PyTorch.

An implementation of Qian et al., "Realtime and Robust Hand Tracking from Depth", CVPR 2014.

    import torchhand as th
    tracker = th.Tracker(th.TrackerConfig.load("paper.yaml"))
    result = tracker.step(depth_mm)          # FrameResult: pose (26,), joints (21, 3), status, timings
"""
from .cost import Cost, CostConfig, CostTerms, ObservationTensors
from .model.hand import HandModel, SphereTable
from .model.layout import DOF_NAMES, EVAL_JOINTS, JOINT_NAMES
from .optim.icp_pso import OptimConfig, Optimizer, OptimResult
from .optim.particles import init_particles
from .sensing.camera import Camera
from .sensing.observation import DepthInputError, Observation, ObservationConfig, observe
from .tracker import FrameResult, Tracker, TrackerConfig

__version__ = "0.1.0"
# torchhand.allocator is also a script (python -m torchhand.allocator), so the package must not import it
# itself (runpy warns when it finds the module imported already): its public functions load on first use.
_ALLOCATOR_API = ("stop_tensor_cache", "tensor_cache_stats", "use_tensor_cache")


def __getattr__(name: str):
    if name in _ALLOCATOR_API:
        from . import allocator

        return getattr(allocator, name)
    raise AttributeError(f"module 'torchhand' has no attribute {name!r}")


def __dir__():
    return sorted({*globals(), *_ALLOCATOR_API})

__all__ = [
    "Camera", "Cost", "CostConfig", "CostTerms", "DOF_NAMES", "DepthInputError", "EVAL_JOINTS", "FrameResult",
    "HandModel", "JOINT_NAMES", "Observation", "ObservationConfig", "ObservationTensors", "OptimConfig",
    "OptimResult", "Optimizer", "SphereTable", "Tracker", "TrackerConfig", "init_particles", "observe",
    "stop_tensor_cache", "tensor_cache_stats", "use_tensor_cache",
]
