"""What a scenario's numbers may be: a physical range for each, and the sizes the twin can run.

A value outside these is no device, fluid or wire there is (viscosity 1e-300 Pa s, a pitch of
1e300 um, a 1e300 V amplifier): the plant's step would fail on it, so the scenario refuses it when
it is loaded, naming the range and what the number is. The ranges are generous, and the FMU steps
at their ends (tried: 1 um and 1 cm pitches, 0.1 um and 1 cm heights, 10 kV on a liquid of
1e-4 Pa s and permittivity 200, a 1000 s step). ``nanowire_core.scenario`` applies the [[wires]]
ranges to [nominal] too.
"""

from __future__ import annotations

from dataclasses import dataclass

from plant_fmu.chip import MAX_STRUCTURE_SIZE, MAX_SUBSTEPS


@dataclass(frozen=True)
class Range:
    """lo <= value <= hi, in unit; ``what`` tells the reader of an error what the number is."""

    lo: float
    hi: float
    unit: str
    what: str


# [device]: electrode arrays from lithography's micrometres to a hand-made chip's centimetre, and
# amplifiers from a millivolt to a 10 kV high-voltage supply. The array's side stays within 20
# (400 electrodes, each a decision variable of the controllers' every step).
DEVICE = {
    "rows": Range(1, 20, "", "electrode rows"),
    "cols": Range(1, 20, "", "electrode columns"),
    "pitch_um": Range(1.0, 1e4, "um", "the electrodes' centre-to-centre distance; the paper's is 300"),
    "electrode_radius_um": Range(0.1, 5e3, "um", "an electrode disk's radius; the paper's is 75"),
    "height_um": Range(0.1, 1e4, "um", "the wires' height over the array; the paper's is 100"),
    "u_bound_V": Range(1e-3, 1e4, "V", "the amplifiers' voltage bound; the paper's is 200 or 500"),
    "ac_electrode_radius_um": Range(0.1, 1e4, "um", "an AC electrode disk's radius; the default is 150"),
    "ac_electrode_gap_um": Range(0.1, 1e4, "um", "the AC electrodes' gap to the wires' region; the default is 75"),
    "cover_height_um": Range(0.1, 1e4, "um", "the channel's cover over the array; the default is 300"),
}

# [fluid]: the liquids electrokinetics works in, from the thinnest solvents (acetone 3e-4 Pa s) to
# the thickest silicone oils and glass-forming melts, permittivities from an oil's 2 to formamide's
# 110 and beyond, and any temperature a chip can hold a liquid at (it sets the Brownian motion).
FLUID = {
    "viscosity_Pa_s": Range(1e-4, 1e4, "Pa s", "the liquid's dynamic viscosity: water 0.001, mineral oil 0.217"),
    "relative_permittivity": Range(1.0, 200.0, "", "the liquid's: mineral oil 2.17, water 80"),
    "temperature_K": Range(1.0, 1000.0, "K", "the liquid's; room temperature is 298"),
}

# [ac]: electro-rotation of a wire turns it a few turns a second at most; either sense.
AC = {
    "omega_rad_s": Range(-1e3, 1e3, "rad/s", "the wires' nominal rotation rate in the AC field; the paper's is 1"),
}

# [run]: a control step from a fast camera's microsecond to a slow process's quarter hour; runs of up
# to ten million steps (twelve days at the paper's 0.1 s); seeds as large as TOML integers.
# A tolerance far below the wires' Brownian jitter is allowed: such a run never arrives and ends
# at max_steps.
RUN = {
    "dt_s": Range(1e-6, 1e3, "s", "the control step; the paper's is 0.1"),
    "max_steps": Range(1, 10_000_000, "", "the run's longest length in steps"),
    "tolerance_um": Range(1e-12, 1e4, "um", "how near its target a wire has arrived; the paper's is 5"),
    "seed": Range(0, 2**63 - 1, "", "the noise generator's seed"),
    "substeps": Range(1, MAX_SUBSTEPS, "", "the plant's fewest RK4 substeps a step; the default is 10"),
    "command_timeout_s": Range(1e-3, 3600.0, "s", "how old a command may be in realtime mode; the default is 0.5"),
}

# [[wires]] and [nominal]: nanowires from 10 nm to a millimetre long and 1 nm to 100 um thick; zeta
# potentials within a volt (measured ones are within a few hundred millivolts, of either sign); the
# rotation and alignment factors within a few times the paper's 1, rotation of either sense.
# A heading within one turn either way is every heading.
WIRE = {
    "theta_deg": Range(-360.0, 360.0, "deg", "the wire's start heading"),
    "zeta_par_V": Range(-1.0, 1.0, "V", "the zeta potential along the wire; the paper's are 0.1 to 0.3"),
    "zeta_perp_V": Range(-1.0, 1.0, "V", "the zeta potential across the wire; the paper's are 0.1 to 0.2"),
    "epsilon": Range(-10.0, 10.0, "", "the wire's AC rotation factor; the paper's are 0.6 to 1.4"),
    "kappa": Range(0.0, 100.0, "", "the wire's DC alignment factor; the paper's is 1"),
    "length_um": Range(0.01, 1e3, "um", "the wire's length; the paper's is 10"),
    "diameter_um": Range(1e-3, 100.0, "um", "the wire's diameter; the paper's is 0.2"),
}

# [sensing]: a microscope camera's noise, latency and lost detections.
SENSING = {
    "position_noise_um": Range(0.0, 100.0, "um", "the camera's position noise (standard deviation)"),
    "heading_noise_deg": Range(0.0, 90.0, "deg", "the camera's heading noise (standard deviation)"),
    "latency_steps": Range(0, 100, "", "how many steps old the published poses are"),
    "dropout": Range(0.0, 0.9, "", "the probability that a wire is not detected in a frame"),
}

# The scenario's name names its recordings (recordings/<name>-<UTC time>.mcap): it must leave room
# in a file name's 255 bytes.
MAX_NAME_LENGTH = 100
# The plant FMU is built for 1 to 99 wires (plant_fmu.chip.MAX_STRUCTURE_SIZE): its C and the
# controllers' problems grow with every wire (3 states each), and a million would never build.
MAX_WIRES = MAX_STRUCTURE_SIZE
