"""Transfer: learn weights on the canonical task, predict the actual task (features, planning,
IRL, prediction, baselines, statistics). Pure numpy/pandas: reads and writes no files.
"""

from pipeline.transfer.adaptive import AdaptiveConfig, AdaptiveParams
from pipeline.transfer.design import (
    DesignReport,
    design_report,
    format_comparison,
    format_report,
    populations,
)
from pipeline.transfer.features import FEATURE_NAMES, N_FEATURES, state_features
from pipeline.transfer.planning import best_actions, value_iteration
from pipeline.transfer.stage import (
    TransferConfig,
    TransferTables,
    gap_by_step,
    summarise_predictions,
    transfer_study,
)
from pipeline.transfer.stats import cosine_to_truth

__all__ = ["FEATURE_NAMES", "N_FEATURES", "AdaptiveConfig", "AdaptiveParams", "DesignReport",
           "TransferConfig", "TransferTables", "best_actions", "cosine_to_truth", "design_report",
           "format_comparison", "format_report", "gap_by_step", "populations", "state_features",
           "summarise_predictions", "transfer_study", "value_iteration"]
