"""State estimation: noise covariances (2.57), DARE and steady-state Kalman gains (2.63),
the Kalman filter (2.34) and the iterative learning observer (4.31)-(4.33)."""

from .batch_kalman import BatchKFState, bkf_correct, bkf_gains, bkf_init, bkf_predict
from .ilo import ILO
from .kalman import KalmanFilter
from .noise import Noise
from .riccati import dare, incremental_kalman_gain, kalman_gain

__all__ = ["Noise", "dare", "kalman_gain", "incremental_kalman_gain", "KalmanFilter", "ILO"]
