"""Build of the optional compiled cyclic CAN path (everything else is in pyproject.toml).

drivers/canopen402/_cyclic.c: the SYNC/RPDO sends and the TPDO read of LegDrives in C (the same system
calls and results as the Python path, without Python's per-call and per-frame work; docs/timing.md).
`optional=True`: a host without a C compiler or Python headers installs without it, and the driver
runs its pure-Python path (drivers/canopen402/driver.py picks it when the module is absent).
"""

from setuptools import Extension, setup

setup(
    ext_modules=[
        Extension(
            "drivers.canopen402._cyclic",
            ["drivers/canopen402/_cyclic.c"],
            # no FMA contraction: lmin + counts * mpc rounds twice, as the Python path's float operations
            extra_compile_args=["-O2", "-ffp-contract=off"],
            optional=True,
        )
    ]
)
