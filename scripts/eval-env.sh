# Sourced by the run scripts under results/: strict mode, the repository root as the working
# directory, `shared` (the shared data, $SHARED or ../shared), a register_eval built from the
# tree as `e` (or the one $E names, a binary copied aside so that the tree can change while it
# runs), and the benchmarks' CT and bone mask as `dev`, `vhf` and `abd`.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
shared="${SHARED:-../shared}"
if [ -n "${E:-}" ]; then
  e="$E"
else
  cargo build --release --example register_eval
  e=target/release/examples/register_eval
fi
dev=("$shared/data/cxr.nii.gz" "$shared/data/mask.nii.gz")
vhf=("$shared/data/vhf.nii.gz" "$shared/data/vhf_bone.nii.gz")
abd=("$shared/data/abdomen_pelvis.nii.gz" "$shared/data/abdomen_pelvis_bone.nii.gz")
