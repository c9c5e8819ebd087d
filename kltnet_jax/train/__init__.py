"""Training machinery shared by stage 1 (CoarseFlowNet) and stage 2 (TriPatchRefiner): the loop,
its configs, checkpoints and exported weights, metrics logs, and stage-1 augmentation.

Model-agnostic: a stage supplies a pure ``loss_fn(params, batch, key)``, initial parameters and a
deterministic ``batch_fn(step)``; ``fit`` does the rest in a run directory.
"""

from kltnet_jax.io import machine_info as machine_info
from kltnet_jax.io import param_count as param_count
from kltnet_jax.io import read_params_metadata as read_params_metadata
from kltnet_jax.io import save_params as save_params

from ._augment import AugmentConfig as AugmentConfig
from ._augment import ColorJitterConfig as ColorJitterConfig
from ._augment import augment_pair as augment_pair
from ._augment import hflip as hflip
from ._augment import photometric as photometric
from ._augment import random_crop as random_crop
from ._augment import random_hflip as random_hflip
from ._checkpoint import RunCheckpoints as RunCheckpoints
from ._checkpoint import load_params as load_params
from ._checkpoint import run_summary as run_summary
from ._config import LoopConfig as LoopConfig
from ._config import OptimConfig as OptimConfig
from ._loop import ConfigMismatchError as ConfigMismatchError
from ._loop import FitResult as FitResult
from ._loop import NonFiniteLossError as NonFiniteLossError
from ._loop import TrainState as TrainState
from ._loop import compiled_train_step as compiled_train_step
from ._loop import fit as fit
from ._loop import make_train_step as make_train_step
from ._loop import run_identity as run_identity
from ._metrics import MetricsWriter as MetricsWriter
from ._metrics import read_metrics as read_metrics
from ._optim import make_optimizer as make_optimizer
from ._optim import make_schedule as make_schedule
from ._parallel import data_mesh as data_mesh
from ._parallel import initialize_distributed as initialize_distributed
from ._parallel import is_primary as is_primary
from ._parallel import replicate as replicate
from ._parallel import shard_batch as shard_batch
from ._precision import mixed_apply as mixed_apply
