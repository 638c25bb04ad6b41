# The render kernel variants' names (RenderKernel::name, what VOLT_RENDER_KERNEL takes), the
# default first; sourced by run_all.sh and scale.sh. A unit test in
# crates/volt-render/src/backend/cuda/render.rs checks the list against RenderKernel::ALL.
# shellcheck disable=SC2034
VOLT_KERNEL_VARIANTS="compiler r96 r80 r64 flat flat-r96 flat-r80 vote vote-r96 pf pf-r96 flat-pf flat-pf-r96 queue queue-r96 queue-run queue-run-r96 ahead ahead-r96 ahead4 ahead-all ahead-run ahead4-run split split-r96 split-r80"
