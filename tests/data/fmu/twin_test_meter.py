"""A tiny pythonfmu slave for the FMU import tests: it meters an input (MWh, the hour's input
times its gain) and cannot save its state, so a run with it cannot resume."""

from pythonfmu import Fmi2Causality, Fmi2Slave, Fmi2Variability, Integer, Real


class twin_test_meter(Fmi2Slave):
    description = "meters an input, for twin's tests"

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.gain = 1.0
        self.seed = 0
        self.x = 0.0
        self.total = 0.0
        self.register_variable(Real("gain", causality=Fmi2Causality.parameter,
                                    variability=Fmi2Variability.tunable))
        self.register_variable(Integer("seed", causality=Fmi2Causality.parameter,
                                       variability=Fmi2Variability.fixed))
        self.register_variable(Real("x", causality=Fmi2Causality.input))
        self.register_variable(Real("total", causality=Fmi2Causality.output))

    def do_step(self, current_time, step_size):
        if self.x < 0:
            return False
        self.total += self.gain * self.x * step_size / 3600.0
        return True
