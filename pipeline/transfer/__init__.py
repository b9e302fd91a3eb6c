"""Transfer: learn weights on the canonical task, predict the actual task (features, planning,
IRL, prediction, baselines, statistics). Pure numpy/pandas: reads and writes no files.
"""

from pipeline.transfer.features import FEATURE_NAMES, N_FEATURES, state_features
from pipeline.transfer.planning import best_actions, value_iteration
from pipeline.transfer.stage import TransferConfig, TransferTables, summarise_predictions, transfer_study
from pipeline.transfer.stats import cosine_to_truth

# Bump when this stage's results change (weights, predictions, summary and tests):
# outputs made by another version are redone. The package version is not part of the
# up-to-date key (pipeline/jobs/keys.py), so a release does not redo every output.
ALGORITHM_VERSION = 1

__all__ = ["ALGORITHM_VERSION", "FEATURE_NAMES", "N_FEATURES", "TransferConfig", "TransferTables",
           "best_actions", "cosine_to_truth", "state_features", "summarise_predictions",
           "transfer_study", "value_iteration"]
