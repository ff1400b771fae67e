"""NIRISS detector facts for AMI: SUB80, pixel scales, noise constants and DQ bits."""

from __future__ import annotations

from enum import IntFlag

#: SUB80 subarray shape (rows, columns) and frame time in seconds.
SUB80_SHAPE = (80, 80)
TFRAME_SUB80 = 0.07544
#: The bottom rows of SUB80 are reference pixels (no light).
SUB80_REFERENCE_ROWS = 4
#: Distortion-corrected pixel scale at the reference pixel, mas/pixel (x, y).
PIXEL_SCALE_MAS = (65.3249, 65.7226)
#: Gain (e-/DN) and read noise (e-), STScI bad-pixel code constants.
GAIN = 1.61
READ_NOISE_E = 18.3
#: Brightest pixel to stay under (e-) for < 1 % charge migration.
CHARGE_MIGRATION_LIMIT_E = 30000.0


class DQ(IntFlag):
    """JWST data-quality bits used by ami3."""

    DO_NOT_USE = 1
    SATURATED = 2
    JUMP_DET = 4
    DROPOUT = 8
    OUTLIER = 16
    PERSISTENCE = 32
    DEAD = 1024
    HOT = 2048
    WARM = 4096
    LOW_QE = 8192
    NONLINEAR = 65536
    REFERENCE_PIXEL = 2**31


#: Bits AMI treats as bad by default.
AMI_BAD_BITS = DQ.DO_NOT_USE | DQ.JUMP_DET
