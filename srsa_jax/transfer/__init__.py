"""Zero-shot transfer of skills: every source policy on every target task (see run.py).

rollout: the jitted chunk rollout and its seeding; plan: which episodes each chunk runs;
results: the result type, the resumable matrix file, CSV and heatmap; run: the resumable run.
"""

from srsa_jax.transfer.plan import (
    ChunkLayout,
    ChunkPlan,
    plan_chunks,
    plan_layout,
    slot_utilisation,
)
from srsa_jax.transfer.results import (
    CSV_FILE,
    HEATMAP_FILE,
    MATRIX_FILE,
    ProgressInfo,
    Source,
    TransferResult,
    load_partial,
    save_partial,
    wilson_interval,
    write_csv,
    write_heatmap,
)
from srsa_jax.transfer.rollout import (
    PolicyFns,
    default_policy_fns,
    episode_reset_key,
    local_mesh,
    make_chunk_rollout,
)
from srsa_jax.transfer.run import (
    PairEvaluation,
    TransferConfig,
    evaluate_single,
    evaluate_transfer,
    load_sources,
    order_sources,
    transfer_matrix,
)

__all__ = [
    "CSV_FILE",
    "HEATMAP_FILE",
    "MATRIX_FILE",
    "ChunkLayout",
    "ChunkPlan",
    "PairEvaluation",
    "PolicyFns",
    "ProgressInfo",
    "Source",
    "TransferConfig",
    "TransferResult",
    "default_policy_fns",
    "episode_reset_key",
    "evaluate_single",
    "evaluate_transfer",
    "load_partial",
    "load_sources",
    "local_mesh",
    "make_chunk_rollout",
    "order_sources",
    "plan_chunks",
    "plan_layout",
    "save_partial",
    "slot_utilisation",
    "transfer_matrix",
    "wilson_interval",
    "write_csv",
    "write_heatmap",
]
