"""The largest magnitude a sample may have, per sensor (units as on the wire).

Far beyond any sensor made (high-g accelerometers: ±4,000 m/s²; gyros: ±70 rad/s;
magnetometers: ±5,000 µT), so only a broken sensor or a damaged payload reaches them. A number
past them is no measurement and would overflow the filters' arithmetic (a gyro rate of
1e124 rad/s squared is infinite): the batch is rejected ``out_of_range`` like any other bad
input, and a noise hint past them is refused. The compiled checks take these as constants
(``batch_kernel.check_batch``); ``service.core.kernel_cache`` recompiles when they change.
"""

_RANGE = "any sensor's range"
SAMPLE_LIMITS = {"acc": (1e5, "m/s²", _RANGE), "gyr": (1e4, "rad/s", _RANGE), "mag": (1e5, "µT", _RANGE)}
