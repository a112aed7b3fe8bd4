"""Identification of the AUV model (thesis 4.2 - 4.4): STEP trials, CSV logs, filtering and
validation, integral least squares (eqs. 4.28 - 4.32), gradient fit through simulations."""

from .filtering import DelayCheck, FilterConfig, FilteredTrial, delay_check, filter_trial, valid_segments
from .gradient_fit import GradientFitResult, gradient_fit
from .integral_ls import (TERMS, THESIS_TERMS, Aggregate, LSResult, aggregate, check_excitation,
                          integral_least_squares, regressors, to_physical)
from .logs import COLUMNS, read_trial_csv, write_trial_csv
from .pipeline import Identification, TrialReport, identify
from .trials import SensorNoise, Trial, step_sequence, synthesize_trials

__all__ = ["COLUMNS", "TERMS", "THESIS_TERMS", "Aggregate", "DelayCheck", "FilterConfig", "FilteredTrial",
           "GradientFitResult", "Identification", "LSResult", "SensorNoise", "Trial", "TrialReport",
           "aggregate", "check_excitation", "delay_check", "filter_trial", "gradient_fit", "identify",
           "integral_least_squares", "read_trial_csv", "regressors", "step_sequence", "synthesize_trials",
           "to_physical", "valid_segments", "write_trial_csv"]
