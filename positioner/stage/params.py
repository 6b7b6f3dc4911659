"""Every physical constant of the rig, once, with its unit and its source.

Sources are Yu & Kim (2010): Table I (motor and magnet matrix), Table II (2D-VD-11SO Hall
sensor), Section IV (mass, inertias, stiffnesses, eq. 9 constants), Fig. 2 (sensor
geometry), Section V (A/D and D/A cards). Values the paper does not give are marked
"assumed:" with the reason. All values are SI unless the name says otherwise.

The objects here are frozen dataclasses: the simulator builds its plant from one instance and
the controller builds its model from another, so they can differ (a mis-modelled plant is one
constructor argument away).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

MU0 = 4e-7 * math.pi  # vacuum permeability, H/m

# --- Table I: planar motor armatures and magnet matrix -------------------------------------
PITCH_M = 50.977e-3  # Table I: pitch l = 50.977 mm
GAMMA1 = 2.0 * math.pi / PITCH_M  # Table I: fundamental wave number 123.25 1/m
N_M = 0.5  # Table I: number of motor pitches N_m = 1/2
ETA0 = 3.5246e6  # Table I: turn density, turns/m^2
MU0_M0_T = 0.71  # Table I: equivalent magnet remanence mu0*M0, T
Z0_M = 2.3e-3  # Table I: nominal motor air gap z0
MAGNET_ARRAY_WIDTH_M = 12.7e-3  # Table I
MAGNET_MATRIX_SIZE_M = 0.3048  # Table I: 304.8 x 304.8 mm
G_M3 = 1.072e-5  # Section IV, eq. 9: motor geometric constant G
# eq. 9: K = 1/2 mu0 M0 eta0 Nm G, the force constant before the gap factor e^(-gamma1 z)
MOTOR_K_N_PER_A = 0.5 * MU0_M0_T * ETA0 * N_M * G_M3  # = 6.71 N/A

# --- Section IV: platen --------------------------------------------------------------------
MASS_KG = 1.52  # Section IV: total platen mass M
I_XX, I_YY, I_ZZ = 0.0037, 0.0019, 0.0022  # Section IV: principal moments of inertia, kg m^2
K_Z = 620.0  # Section IV: effective spring constant Kz, N/m (eq. 11)
K_THETA = 65.0  # Section IV: K_theta, N m/rad (eq. 12)
K_PHI = 87.0  # Section IV: K_phi, N m/rad (eq. 12)
PLATEN_SIZE_M = (170.18e-3, 152.40e-3, 53.34e-3)  # Section II

# --- Control loop (Section IV/V) ------------------------------------------------------------
SAMPLE_PERIOD_S = 1e-3  # Section IV: "The sampling frequency of 1 kHz was selected"
COMMAND_DELAY_S = 0.2e-3  # DESIGN.md section 4: modelled compute + transfer time d (assumed)

# --- Sensor geometry (Fig. 2, eq. 1, eq. 8) -------------------------------------------------
AB_M = 63.5e-3  # Section III, eq. 8: lateral distance AB between sensors A and B
# A to C in y: the platen is 152.40 mm wide (Section II) and Fig. 2 puts A 13.77 mm and C
# 49.73 mm from opposite edges: 152.40 - 13.77 - 49.73 = 88.90 mm, i.e. 1.744 pitch, which is
# eq. 1's (1/4 + n/2) spacing with n = 3 to within 2.2 deg electrical.
AC_M = 152.40e-3 - 13.77e-3 - 49.73e-3
# Fig. 2: h_Ax = 33.57 mm and h_Cx = 33.47 mm: C sits 0.10 mm off A's x.
C_X_OFFSET_M = 33.57e-3 - 33.47e-3


SENSOR_HEIGHT_M = 2.0e-3  # assumed: the Hall sensors' height above the armature plane (below)


def _sensor_points() -> np.ndarray:
    """Platen-frame (x, y) of sensors A, B, C. assumed: A's absolute place (the paper gives
    edge distances from a drawing whose reference edges are not legible); the relative
    geometry AB and AC is as derived above."""
    ax, ay = -AB_M / 2.0, -AC_M / 2.0
    return np.array([[ax, ay], [ax + AB_M, ay], [ax + C_X_OFFSET_M, ay + AC_M]])


@dataclass(frozen=True)
class HallParams:
    """Table II and the A/D path of Section V, as designed: the datasheet's sensor on the
    drawing's place. A built rig differs within its tolerances (``stage.build``); the
    simulator draws those, and nothing outside it reads them."""

    sensitivity_v_per_t: float = 0.400  # Table II: 400 mV/T at Ic = 2 mA
    offsets_v: tuple[float, ...] = (0.0,) * 6  # Table II: offset voltage 0 +- 3 mV
    gains: tuple[float, ...] = (1.0,) * 6  # sensitivity of each channel / Table II's
    # each sensor's rotation about z on the platen, rad (A, B, C); 0 as drawn (Fig. 2)
    rotations_rad: tuple[float, ...] = (0.0,) * 3
    resolution_t: float = 2e-6  # Table II: resolution 2 uT (added as white field noise)
    # assumed: electronics noise referred to the sensor output, V rms per sample. Section V:
    # "The position noise is mainly caused by the Hall-effect sensors' electronics and the
    # unsteady airflow"; set so the paper's decoder, calibrated by the paper's own model
    # (eqs. 2-7), reproduces 6 um rms at hold (x 5.2, y 6.5 um at 36 uV; 4.3, 5.4 at 30 uV)
    electronics_noise_v: float = 36e-6
    # assumed: height of each sensor's sensitive volume above the armature plane (A, B, C).
    # The sensor sits in its package on a carrier board under the platen, so it reads the
    # field 2 mm higher than the motor gap: at 4.3 mm b1 is 0.149 T (60 mV peak, 18 uT/um)
    # and b5/b1 = -0.034, which leaves a harmonic-blind decoder ~180 um rms of cyclic error
    # (0.48 mm at the motor gap itself, DESIGN.md section 5).
    height_offsets_m: tuple[float, ...] = (SENSOR_HEIGHT_M,) * 3
    # NI-6221 (Section V): 16-bit A/D; the +-0.2 V range (LSB 6.1 uV ~ 0.7 um) because on
    # +-10 V one LSB is ~33 um, far above the 10 um resolution of Section V (DESIGN.md 5).
    adc_range_v: float = 0.2
    adc_bits: int = 16


@dataclass(frozen=True)
class LaserParams:
    """Three laser distance sensors for z, theta, phi (Section II).
    assumed: positions (a triangle inside the platen outline) and noise/resolution."""

    points_m: tuple[tuple[float, float], ...] = ((0.060, 0.055), (-0.060, 0.055), (0.0, -0.060))
    noise_m: float = 0.2e-6
    resolution_m: float = 0.1e-6


@dataclass(frozen=True)
class ArmatureParams:
    """Three planar-motor armatures (Section II/IV). assumed (DESIGN.md section 5): two drive
    along x on lines offset in +-y (their difference gives the torque about z), the third
    drives along y; the three vertical forces give fz, tau_x, tau_y."""

    # the x-armatures drive on lines 116.9 mm apart: see PSI_LEVER_M
    points_m: tuple[tuple[float, float], ...] = ((0.030, 0.05845), (0.030, -0.05845), (-0.055, 0.0))
    drive_axes: tuple[int, ...] = (0, 0, 1)  # 0: drives along world x, 1: along world y
    # assumed: the armature plane lies this far below the platen's centre of mass, so
    # horizontal forces also tilt the platen (coupling that the allocation inverts)
    cm_height_m: float = 0.020
    k_n_per_a: float = MOTOR_K_N_PER_A
    max_current_a: float = 3.0  # assumed: current amplifier limit per phase
    amp_a_per_v: float = 0.5  # assumed: transconductance amplifier on each NI-6703 output
    dac_range_v: float = 10.0  # Section V: NI-6703 +-10 V, 16 bit
    dac_bits: int = 16


@dataclass(frozen=True)
class DisturbanceParams:
    """Air-bearing and umbilical-cable disturbances. assumed: the paper names them
    (Section IV: integrators remove "the steady-state error introduced by the aerostatic
    bearings and the umbilical cables"; Section V: "unsteady airflow") but gives no numbers."""

    bias_wrench: tuple[float, ...] = (0.030, -0.020, 0.05, 2e-4, -3e-4, 1e-4)  # N, N m
    force_noise_n: float = 0.005  # rms of band-limited airflow force noise, x/y/z (N)
    torque_noise_nm: float = 1e-4  # rms, about x/y/z (N m)
    noise_corner_hz: float = 30.0  # first-order corner of the airflow noise
    damping_n_s_per_m: float = 2.0  # viscous drag of the air film in x/y (N s/m)
    damping_nm_s_per_rad: float = 0.003  # about z
    # assumed: the air film damps the vertical modes (z, theta, phi) at this damping ratio,
    # so a platen left on its bearings comes to rest instead of ringing forever
    vertical_damping_ratio: float = 0.1


@dataclass(frozen=True)
class RigParams:
    """The whole rig. The simulator and the controller each hold one instance."""

    mass_kg: float = MASS_KG
    inertia: tuple[float, float, float] = (I_XX, I_YY, I_ZZ)
    k_z: float = K_Z
    k_theta: float = K_THETA
    k_phi: float = K_PHI
    gamma1: float = GAMMA1
    z0_m: float = Z0_M
    # DESIGN.md section 5: mu0*Ms = 0.355 T per sub-array, i.e. Table I's 0.71 T split
    # between the two superimposed Halbach arrays (assumed, b1 = 0.253 T at the surface)
    mu0_ms_t: float = MU0_M0_T / 2.0
    harmonics: tuple[int, ...] = (1, 5, 9)
    # assumed: the matrix phase origin (where theta_x = 0) relative to the world origin
    field_origin_m: tuple[float, float] = (0.0, 0.0)
    sensor_points_m: tuple[tuple[float, float], ...] = field(
        default_factory=lambda: tuple(map(tuple, _sensor_points().tolist()))
    )
    hall: HallParams = HallParams()
    laser: LaserParams = LaserParams()
    armature: ArmatureParams = ArmatureParams()
    disturbance: DisturbanceParams = DisturbanceParams()
    sample_period_s: float = SAMPLE_PERIOD_S
    command_delay_s: float = COMMAND_DELAY_S

    def with_(self, **changes: object) -> RigParams:
        return replace(self, **changes)  # type: ignore[arg-type]


NOMINAL = RigParams()

# Section IV: "The controller of the rotation about the z-axis has a gain of 1.87e3." As a
# torque gain (N m/rad) on I_zz that loop would cross over at 147 Hz with 5 deg of phase
# margin. Read as N/rad of the force couple of the two x-armatures, the torque gain is
# 1.87e3 * lever: with the lever equal to I_zz/M * 1.51e5/1.87e3 = 116.9 mm it is exactly the
# loop of eq. 13 scaled by I_zz/M (the same crossover and margin as x). assumed: that lever,
# which also places the x-armatures (+-58.45 mm, inside the 152.40 mm platen width).
PSI_GAIN_N_PER_RAD = 1.87e3
PSI_LEVER_M = 2 * 0.05845
