"""Visual-inertial odometry back end (GTSAM) and trajectory metrics (evo), tracker-agnostic.

Feed it :class:`FrameObservations` (pixels + 2x2 pixel information per observation) from any
tracker -- :func:`observations_from_tracks` makes them from ``tracks / valid / weights`` arrays --
with IMU samples, calibration and an initial state; :func:`run_vio` returns the estimated
trajectory.  The metrics compare it with ground truth (ATE after SE(3) or 4-DoF alignment, RPE).
:func:`run_sequence` does it all for a recorded sequence and any front end (track, estimate,
score; ``kltnet vio`` is it plus :func:`write_sequence_run`).

This layer imports numpy, gtsam, evo, ``kltnet_jax.geometry`` (landmark triangulation), jax and
jaxlie (``jax_backend``, the differentiable back end in progress) and, for the plot only,
matplotlib; nothing of the tracker, models or training.
"""

from ._backend import VioFailure as VioFailure
from ._backend import VioResult as VioResult
from ._backend import VioStream as VioStream
from ._backend import WindowView as WindowView
from ._backend import run_vio as run_vio
from ._config import VioConfig as VioConfig
from ._metrics import AteResult as AteResult
from ._metrics import RpeResult as RpeResult
from ._metrics import align_4dof as align_4dof
from ._metrics import associate as associate
from ._metrics import ate as ate
from ._metrics import from_evo_trajectory as from_evo_trajectory
from ._metrics import read_tum as read_tum
from ._metrics import rpe as rpe
from ._metrics import to_evo_trajectory as to_evo_trajectory
from ._metrics import trajectory_metrics as trajectory_metrics
from ._metrics import write_tum as write_tum
from ._observations import DEFAULT_SIGMA_PX as DEFAULT_SIGMA_PX
from ._observations import observations_from_tracks as observations_from_tracks
from ._observations import pixel_information as pixel_information
from ._observations import segment_track_ids as segment_track_ids
from ._plot import plot_top_view as plot_top_view
from ._sequence import SUMMARISED as SUMMARISED
from ._sequence import ImuInput as ImuInput
from ._sequence import SequenceRun as SequenceRun
from ._sequence import SequenceRunConfig as SequenceRunConfig
from ._sequence import differenced_velocity as differenced_velocity
from ._sequence import metrics_table as metrics_table
from ._sequence import replay_backend as replay_backend
from ._sequence import run_sequence as run_sequence
from ._sequence import summarise_runs as summarise_runs
from ._sequence import summary_table as summary_table
from ._sequence import write_sequence_run as write_sequence_run
from ._types import Calibration as Calibration
from ._types import FrameObservations as FrameObservations
from ._types import ImuData as ImuData
from ._types import ImuNoise as ImuNoise
from ._types import VioState as VioState
