"""The on-disk rollout dataset (design §1), by level: `store` (the format of `out_dir/<game>/`:
shards, manifest, checks, lazy memory-mapped loading), `sampling` (segment and frame sampling by
index, on top of `store`) and `collection` (collection with the random policy, writing through
`store`). The names other modules use are re-exported here."""

from wmjax.data.collection import (
    COLLECT_FLAGS,
    CollectArgs,
    CollectSettings,
    OtherSettings,
    attempt_actions,
    collect,
)
from wmjax.data.sampling import FrameIndex, all_segment_starts, gather_windows, sample_segments
from wmjax.data.store import (
    ARRAY_FILES,
    FORMAT_VERSION,
    MANIFEST,
    SHARD_META,
    DatasetError,
    Rollout,
    RolloutSequence,
    is_complete,
    load_split,
    read_manifest,
)

__all__ = [
    "ARRAY_FILES",
    "COLLECT_FLAGS",
    "FORMAT_VERSION",
    "MANIFEST",
    "OtherSettings",
    "SHARD_META",
    "CollectArgs",
    "CollectSettings",
    "DatasetError",
    "FrameIndex",
    "Rollout",
    "RolloutSequence",
    "all_segment_starts",
    "attempt_actions",
    "collect",
    "gather_windows",
    "is_complete",
    "load_split",
    "read_manifest",
    "sample_segments",
]
