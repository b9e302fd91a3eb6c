"""Transfer: learn weights on the canonical task, predict the actual task (features, planning,
IRL, prediction, baselines, statistics). Pure numpy/pandas: reads and writes no files.
"""

from pipeline.transfer.adaptive import AdaptiveConfig, AdaptiveParams
from pipeline.transfer.features import FEATURE_NAMES, N_FEATURES, state_features
from pipeline.transfer.irl import METHODS as IRL_METHODS
from pipeline.transfer.irl import fit_weights
from pipeline.transfer.planning import TIE_ATOL, TIE_RTOL, best_actions, value_iteration
from pipeline.transfer.predict import predict_sequence, step_q_values
from pipeline.transfer.stage import (
    BASELINES,
    REFERENCES,
    TransferConfig,
    TransferTables,
    cross_validate_adaptive,
    gap_by_step,
    summarise_predictions,
    transfer_participant,
    transfer_study,
)
from pipeline.transfer.stats import cosine_to_truth

# Bump when this stage's results change (weights, predictions, summary and tests):
# outputs made by another version are redone. The package version is not part of the
# up-to-date key (pipeline/jobs/keys.py), so a release does not redo every output.
ALGORITHM_VERSION = 1

__all__ = ["ALGORITHM_VERSION", "BASELINES", "FEATURE_NAMES", "IRL_METHODS", "N_FEATURES", "REFERENCES",
           "TIE_ATOL", "TIE_RTOL", "AdaptiveConfig", "AdaptiveParams", "TransferConfig", "TransferTables",
           "best_actions", "cosine_to_truth", "cross_validate_adaptive", "fit_weights", "gap_by_step",
           "predict_sequence", "state_features",
           "step_q_values", "summarise_predictions", "transfer_participant", "transfer_study",
           "value_iteration"]
