from estimator_cy._control import DelayShaper, LowPass, MasterSide, RobotSide, lpf_coefficient  # noqa: F401
from estimator_cy._delay_estimator import DelayEstimator  # noqa: F401
