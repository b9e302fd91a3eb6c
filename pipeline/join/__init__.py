"""Join: questionnaire ratings (identifying columns dropped on read) + demonstrations ->
per-participant inputs of the transfer (`ParticipantData`). Must not fit or predict.
"""

from pipeline.join.demonstrations import COLUMNS as DEMONSTRATION_COLUMNS
from pipeline.join.demonstrations import read_published_demonstrations, read_session_demonstration
from pipeline.join.questionnaire import Questionnaire, read_questionnaire
from pipeline.join.stage import JoinedStudy, ParticipantData, join

__all__ = ["DEMONSTRATION_COLUMNS", "JoinedStudy", "ParticipantData", "Questionnaire", "join",
           "read_published_demonstrations", "read_questionnaire", "read_session_demonstration"]
