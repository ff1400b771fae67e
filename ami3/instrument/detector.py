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
    """The JWST pixel data-quality flags (jwst/stdatamodels ``dqflags.pixel``), by bit."""

    DO_NOT_USE = 2**0
    SATURATED = 2**1
    JUMP_DET = 2**2
    DROPOUT = 2**3
    OUTLIER = 2**4
    PERSISTENCE = 2**5
    AD_FLOOR = 2**6
    CHARGELOSS = 2**7
    UNRELIABLE_ERROR = 2**8
    NON_SCIENCE = 2**9
    DEAD = 2**10
    HOT = 2**11
    WARM = 2**12
    LOW_QE = 2**13
    RC = 2**14
    TELEGRAPH = 2**15
    NONLINEAR = 2**16
    BAD_REF_PIXEL = 2**17
    NO_FLAT_FIELD = 2**18
    NO_GAIN_VALUE = 2**19
    NO_LIN_CORR = 2**20
    NO_SAT_CHECK = 2**21
    UNRELIABLE_BIAS = 2**22
    UNRELIABLE_DARK = 2**23
    UNRELIABLE_SLOPE = 2**24
    UNRELIABLE_FLAT = 2**25
    OPEN = 2**26
    ADJ_OPEN = 2**27
    FLUX_ESTIMATED = 2**28
    MSA_FAILED_OPEN = 2**29
    OTHER_BAD_PIXEL = 2**30
    REFERENCE_PIXEL = 2**31


#: Bits AMI treats as bad by default.
AMI_BAD_BITS = DQ.DO_NOT_USE | DQ.JUMP_DET
