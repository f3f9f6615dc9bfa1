"""exjax: guaranteed-cost control of a digging excavator arm, and a batch Monte-Carlo
analyser of its guarantees (Gurko et al., ICINCO 2015). Public names only."""
from exjax.config import Config, from_dict
from exjax.control import CONTROLLERS, Gains, min_max_correction, paper_gains
from exjax.dynamics import (
    bias_forces,
    coriolis,
    forward_dynamics,
    friction,
    gravity,
    kinetic_energy,
    mass_matrix,
    potential_energy,
)
from exjax.kinematics import com_positions, joint_positions, tip_jacobian, tip_position
from exjax.params import Arm, Soil, default_arm, default_soil
from exjax.simulate import LoopSpec, Model, Sample, build_model, nominal_sample, rollout, spec_of
from exjax.soil import cut_depth, load_torque, soil_force

__all__ = [
    "Arm", "CONTROLLERS", "Config", "Gains", "LoopSpec", "Model", "Sample", "Soil", "bias_forces",
    "build_model", "com_positions", "coriolis", "cut_depth", "default_arm", "default_soil",
    "forward_dynamics", "friction", "from_dict", "gravity", "joint_positions", "kinetic_energy",
    "load_torque", "mass_matrix", "min_max_correction", "nominal_sample", "paper_gains",
    "potential_energy", "rollout", "soil_force", "spec_of", "tip_jacobian", "tip_position",
]
