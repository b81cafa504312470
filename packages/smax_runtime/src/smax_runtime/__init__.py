"""smax_runtime: what every package of the project runs on, and nothing of QMIX or the search.

- `env`: SMAX construction and the team view of it (stacked, padded observations, world
  state, availability masks as arrays);
- `sides`: the adapter that lets a team trained as SMAX's team 0 play as team 1;
- `devices`: the device mesh, sharding and multi-process helpers;
- `precision`: the matmul dtype for training ("auto" resolves per device);
- `fileio`: atomic, checksummed writes and reads of the files runs leave;
- `memory`: returning freed heap to the OS around compilation, and programs compiled ahead
  of time kept once per process;
- `runloop`: the resumable chunked loop that pretraining and MAP-Elites share.
"""

__version__ = "0.1.0"
