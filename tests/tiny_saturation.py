"""The tiny SaturationLink scenario the adaptation and robust tests train on (k = 2, T = 0.1 s, a
saturation at +-1): small enough for the default suite, with every category recorded."""

from cosim.scenario import (ControllerConfig, ExcitationConfig, ImitatorConfig, Limiter, PlantConfig,
                            Scenario, ValidationConfig)

__all__ = ["tiny_saturation_scenario"]


def tiny_saturation_scenario(tmp_path, sweep=None, **controller) -> Scenario:
    """``controller``: extra ``ControllerConfig`` fields; ``sweep``: a ``SweepConfig`` or None."""
    plant = PlantConfig(fmu="SaturationLink", inputs=("u",), states=("x",), outputs=("x",),
                        input_min=(-1.0,), input_max=(1.0,), ts=0.01,
                        limiters=(Limiter("sat", "x", -1.0, 1.0, "x_limited"),))
    extra = {} if sweep is None else {"sweep": sweep}
    return Scenario(
        name="sat", plant=plant, seed=1, output=str(tmp_path),
        excitation=ExcitationConfig(frequencies=(0.5, 2.0), duration=1.0, runs_per_category=3,
                                    workers=1, test_fraction=0.25),
        imitator=ImitatorConfig(epochs=40, batch_size=256),
        controller=ControllerConfig(hidden=(8,), horizon=0.5, initial_min=(-1.0,), initial_max=(1.0,),
                                    n_train=32, n_holdout=16, epochs=6, batch_size=16, **controller),
        validation=ValidationConfig(initial_state=(0.8,), duration=0.8, n_random=4), **extra)
