"""torchhand: real-time 26-DOF hand tracking from one depth camera on the CPU, in PyTorch.

An implementation of Qian et al., "Realtime and Robust Hand Tracking from Depth", CVPR 2014.

    import torchhand as th
    tracker = th.Tracker(th.TrackerConfig.load("paper.yaml"))
    result = tracker.step(depth_mm)          # FrameResult: pose (26,), joints (21, 3), status, timings
"""
from .allocator import stop_tensor_cache, tensor_cache_stats, use_tensor_cache
from .cost import Cost, CostConfig, CostTerms, ObservationTensors
from .model.hand import HandModel, SphereTable
from .model.layout import DOF_NAMES, EVAL_JOINTS, JOINT_NAMES
from .optim.icp_pso import OptimConfig, Optimizer, OptimResult
from .optim.particles import init_particles
from .sensing.camera import Camera
from .sensing.observation import DepthInputError, Observation, ObservationConfig, observe
from .tracker import FrameResult, Tracker, TrackerConfig

__version__ = "0.1.0"
__all__ = [
    "Camera", "Cost", "CostConfig", "CostTerms", "DOF_NAMES", "DepthInputError", "EVAL_JOINTS", "FrameResult",
    "HandModel", "JOINT_NAMES", "Observation", "ObservationConfig", "ObservationTensors", "OptimConfig",
    "OptimResult", "Optimizer", "SphereTable", "Tracker", "TrackerConfig", "init_particles", "observe",
    "stop_tensor_cache", "tensor_cache_stats", "use_tensor_cache",
]
