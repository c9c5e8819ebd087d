"""Files the package reads and writes outside training: exported weights (a flax msgpack file and
its JSON sidecar), JSON-safe records, arrays cached on disk, and image files as the tracker takes
them (8- or 16-bit, grey or colour).

This layer sits below the models' users (tracker, training, evaluation) and imports only jax,
flax and numpy, so loading shipped weights never pulls in the training stack (optax, orbax).
Run directories and their orbax checkpoints belong to ``kltnet_jax.train``.
"""

from ._arrays import cached_array as cached_array
from ._image import as_uint8 as as_uint8
from ._image import read_image as read_image
from ._image import scale_to_uint8 as scale_to_uint8
from ._json import NO_DEFAULT as NO_DEFAULT
from ._json import UNRECORDED as UNRECORDED
from ._json import config_differences as config_differences
from ._json import dataclass_from_record as dataclass_from_record
from ._json import field_defaults as field_defaults
from ._json import jsonable as jsonable
from ._params import load_exported_params as load_exported_params
from ._params import machine_info as machine_info
from ._params import metadata_path as metadata_path
from ._params import param_count as param_count
from ._params import read_params_metadata as read_params_metadata
from ._params import save_params as save_params
from ._params import update_params_metadata as update_params_metadata
