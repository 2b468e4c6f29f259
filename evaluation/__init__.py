"""Evaluation against a "reality": the sequential stacking task, prediction accuracy and task success.

Not a coordinator role: a client of the stackcause API (the model, on a farm) plus a world
(another physics backend run in this process, standing in for the real robot).

- :mod:`.model`: the world and its episodes (configuration, draws, observation, execution, the world);
- :mod:`.baselines`: the baselines' placement choices;
- :mod:`.plan`: what runs (the strategies' queries, episodes, stability predictions);
- :mod:`.metrics`: accuracy, Brier, calibration, paired tests;
- :mod:`.presentation`: text tables, report.md and its figures.

- :mod:`.bayes`: the information limit of the prediction protocol and the static-rule predictors.

Everything is re-exported here, so ``from stackcause import evaluation as ev`` reaches all of it. The
sequence task's evaluation (issue 19) lives with its query, ``stackcause.coordinator.sequence.evaluation``.
"""

from .baselines import com_choice, com_margins, placed_at, random_choice, support_grid
from .metrics import (accuracy, brier_score, calibration, choice_difference, comparisons, metrics, paired_comparison,
                      prediction_metrics,
                      sign_test_p)
from .model import (ACTUATION_STREAM, BLOCKS_STREAM, CALIBRATION_BINS, FOOTPRINT_M, GRID_STRATEGIES,
                    PREDICT_QUERY_STREAM, PREDICT_SENSOR_STREAM, PREDICT_TOWER_STREAM, QUERY_STREAM, RANDOM_STREAM,
                    SENSOR_STREAM, STEP_STRIDE, STRATEGIES, TOWER_STREAM, WORLD_HAND_ON, EvalConfig, Episode, World,
                    actuation_draw, draw_episode, draw_tower, executed_poses, handed_on, observe, query_seed,
                    settle_in_world, yaw_of)
from .plan import Model, decide, run_episode, run_evaluation, run_predictions, strip_answers
from .presentation import (comparisons_table, format_results, metrics_table, prediction_line, prediction_table,
                           write_report)

__all__ = [name for name in dir() if not name.startswith("_")]
