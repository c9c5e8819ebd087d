"""Visualisation: rerun recordings of tracked sequences, matplotlib figures and markdown tables for
the evaluation."""

from .figures import ablation_bars_figure as ablation_bars_figure
from .figures import precision_curve_figure as precision_curve_figure
from .figures import save_figure as save_figure
from .figures import temporal_boxplot_figure as temporal_boxplot_figure
from .recording import log_sequence as log_sequence
from .recording import log_vio_frame as log_vio_frame
from .recording import log_vio_trajectories as log_vio_trajectories
from .recording import logged_entities as logged_entities
from .recording import new_recording as new_recording
from .recording import track_colors as track_colors
from .recording import weight_ellipses as weight_ellipses
from .recording import write_recording as write_recording
from .tables import format_cell as format_cell
from .tables import markdown_table as markdown_table
