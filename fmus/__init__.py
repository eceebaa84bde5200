"""C sources of cosim's plant FMUs, shipped as package data.

One folder per model (``model.c``, ``config.h``, ``FMI2.xml``, ``FMI3.xml``, ``readme.md``,
``reference.csv``) on the shared runtime in ``runtime/``. The package is importable as
``cosim.fmus`` only so that :func:`cosim.plants.fmus_dir` finds the sources the same way in a
source checkout and in an installed wheel.
"""

__all__: list[str] = []
