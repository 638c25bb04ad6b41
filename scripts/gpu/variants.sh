# The render kernel variants' names (RenderKernel::name, what VOLT_RENDER_KERNEL takes), the
# default first; sourced by run_all.sh and scale.sh. A unit test in
# crates/volt-render/src/backend/cuda/render.rs checks the list against RenderKernel::ALL.
# shellcheck disable=SC2034
VOLT_KERNEL_VARIANTS="segments-last segments-late segments-flat segments-r80 ahead-run compiler ahead4-run split split-r96 split-r80 segments segments-pf segments-flat-pf segments-last-pf"
