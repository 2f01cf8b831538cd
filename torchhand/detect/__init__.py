"""Finger detection (OpenCV) and finger-based hand initialization (Qian et al. 2014, Sec. 4, Eq. 5).

    det = detect_fingers(obs, FingerConfig.from_model(model))   # FingerDetection, iterates as Finger
    best = init_from_fingers(model, obs, det)                   # (theta (26,), cost) or None
"""
from .fingers import Finger, FingerConfig, FingerDetection, block_size, detect_fingers, reference_finger
from .init_pose import (InitConfig, InitHypotheses, StraightFingerKinematics, enumerate_assignments,
                        init_from_fingers, init_hypotheses)

__all__ = ["Finger", "FingerConfig", "FingerDetection", "block_size", "detect_fingers", "reference_finger", "InitConfig",
           "InitHypotheses", "StraightFingerKinematics", "enumerate_assignments", "init_from_fingers",
           "init_hypotheses"]
