"""Join: questionnaire ratings (identifying columns dropped on read) + demonstrations ->
per-participant inputs of the transfer (`ParticipantData`). Must not fit or predict.
"""

from pipeline.join.demonstrations import COLUMNS as DEMONSTRATION_COLUMNS
from pipeline.join.demonstrations import read_published_demonstrations, read_session_demonstration
from pipeline.join.questionnaire import Questionnaire, participants_schema, read_questionnaire
from pipeline.join.stage import JoinedStudy, ParticipantData, join

# Bump when this stage's results change (ratings, explanations, demonstrations, participants):
# outputs made by another version are redone. The package version is not part of the
# up-to-date key (pipeline/jobs/keys.py), so a release does not redo every output.
ALGORITHM_VERSION = 2  # 2: participants.parquet

__all__ = ["ALGORITHM_VERSION", "DEMONSTRATION_COLUMNS", "JoinedStudy", "ParticipantData",
           "Questionnaire", "join", "participants_schema", "read_published_demonstrations",
           "read_questionnaire", "read_session_demonstration"]
