#!/bin/bash
# Volt on Slurm (c): the closing step of a render: check that every frame exists and, where
# ffmpeg is installed, encode them into a video.
#
# Submit it with a dependency on the render array, so that it runs once every task has ended
# (afterany: also when some failed, so that it can say which frames are missing):
#   render=$(sbatch --parsable --array=0-15 scripts/slurm/render.sbatch …)
#   OUT='/shared/run1/frame_%04d.png' ORBIT=360:20 \
#     sbatch --dependency=afterany:$render scripts/slurm/finish.sbatch
# It also runs without Slurm: OUT=… FRAMES=360 bash scripts/slurm/finish.sbatch
#
# Exit status: 0 when all frames are there (and the video, if one was asked for and ffmpeg is
# installed, was written); 1 when frames are missing: it lists them, and resubmitting the same
# render array (same --array, same OUT) renders just those (--resume); 2 on a usage error.
#
# Settings (environment):
#   OUT       output pattern of the render, e.g. '/shared/run1/frame_%04d.png' (first argument instead)
#   FRAMES    number of frames N of the camera path (frames 0..N-1); or
#   ORBIT     N[:ELEVATION] as given to the render (N is taken from it)
#   FIRST     first frame number                     (default 0; with FRAMES=N: FIRST..FIRST+N-1)
#   VIDEO     video file to write (default: video.mp4 beside the frames; "none": no video)
#   FPS       frames per second                      (default 30)
#   CRF       x264 quality, lower is better           (default 18)
#   FFMPEG    ffmpeg binary                          (default: ffmpeg on PATH; absent: no video)
#   CLEAN_TMP=1  remove temporary frames (.NAME.tmp-PID) left by killed tasks; only when no
#             render task of this output runs any more
#
# The #SBATCH lines are defaults; an option on the sbatch command line wins over them.
#
#SBATCH --job-name=volt-finish
#SBATCH --ntasks=1
## Threads for ffmpeg (x264 uses them all).
#SBATCH --cpus-per-task=4
## Memory: ffmpeg holds a few dozen frames.
#SBATCH --mem=2G
#SBATCH --time=00:30:00
## Log (%j: job id), relative to the submit folder (or --chdir). The folder must exist.
#SBATCH --output=volt-finish-%j.out

set -euo pipefail

[ $# -ge 1 ] && OUT=$1
: "${OUT:?set OUT to the output pattern of the render (or give it as the first argument)}"
if [ -z "${FRAMES:-}" ] && [ -n "${ORBIT:-}" ]; then
  FRAMES=${ORBIT%%:*}
fi
if ! [[ "${FRAMES:-}" =~ ^[0-9]+$ ]] || [ "$FRAMES" -eq 0 ]; then
  echo "volt-finish.sbatch: set FRAMES=N (the number of frames) or ORBIT=N[:ELEV] (got FRAMES='${FRAMES:-}')" >&2
  exit 2
fi
FIRST=${FIRST:-0}
case "$OUT" in
  *%*d*) ;;
  *)
    echo "volt-finish.sbatch: OUT must be a numbered pattern such as frame_%04d.png (got '$OUT')" >&2
    exit 2
    ;;
esac
out_dir=$(dirname -- "$OUT")

# The path of frame I: the pattern is printf's (one %d or %0Nd, %% for a literal %), as in volt-render.
# shellcheck disable=SC2059 # the pattern is the format, by design
frame_path() { printf -- "$OUT" "$1"; }

missing=()
for ((i = FIRST; i < FIRST + FRAMES; i++)); do
  p=$(frame_path "$i")
  [ -s "$p" ] || missing+=("$i")
done

tmps=()
if [ -d "$out_dir" ]; then
  while IFS= read -r -d '' t; do tmps+=("$t"); done \
    < <(find "$out_dir" -maxdepth 1 -name '.*.tmp-*' -print0)
fi
if [ ${#tmps[@]} -gt 0 ]; then
  if [ "${CLEAN_TMP:-0}" = 1 ]; then
    rm -f -- "${tmps[@]}"
    echo "volt-finish.sbatch: removed ${#tmps[@]} temporary frame file(s) left by killed tasks"
  else
    echo "volt-finish.sbatch: note: ${#tmps[@]} temporary frame file(s) left by killed tasks" \
      "(e.g. ${tmps[0]}); CLEAN_TMP=1 removes them"
  fi
fi

present=$((FRAMES - ${#missing[@]}))
if [ ${#missing[@]} -gt 0 ]; then
  shown=("${missing[@]:0:20}")
  more=""
  [ ${#missing[@]} -gt 20 ] && more=" …"
  echo "volt-finish.sbatch: MISSING ${#missing[@]} of $FRAMES frames of $OUT: ${shown[*]}$more" >&2
  echo "volt-finish.sbatch: resubmit the same render job (same --array, same OUT): --resume renders only these" >&2
  exit 1
fi
echo "volt-finish.sbatch: all $present frames of $OUT are present"

VIDEO=${VIDEO:-$out_dir/video.mp4}
[ "$VIDEO" = none ] && exit 0
FFMPEG=${FFMPEG:-ffmpeg}
if ! command -v "$FFMPEG" >/dev/null 2>&1; then
  echo "volt-finish.sbatch: $FFMPEG not found: no video (the frames are complete)"
  exit 0
fi
codec=(-c:v libx264 -crf "${CRF:-18}" -preset medium)
encoders=$("$FFMPEG" -hide_banner -encoders 2>/dev/null || true)
if ! grep -q libx264 <<<"$encoders"; then
  echo "volt-finish.sbatch: this ffmpeg has no libx264; using its mpeg4 encoder"
  codec=(-c:v mpeg4 -q:v 2)
fi
# Written under a temporary name (same extension, so ffmpeg picks the container) and renamed.
ext=${VIDEO##*.}
tmp_video="$(dirname -- "$VIDEO")/.$(basename -- "$VIDEO" ".$ext").tmp-$$.$ext"
rm -f -- "$tmp_video"
# yuv420p needs even sizes: pad by one pixel where the frame size is odd.
if "$FFMPEG" -hide_banner -loglevel error -nostdin -y -framerate "${FPS:-30}" \
  -start_number "$FIRST" -i "$OUT" -frames:v "$FRAMES" \
  -vf 'pad=ceil(iw/2)*2:ceil(ih/2)*2' -pix_fmt yuv420p "${codec[@]}" "$tmp_video"; then
  mv -f -- "$tmp_video" "$VIDEO"
  echo "volt-finish.sbatch: wrote $VIDEO ($FRAMES frames at ${FPS:-30} fps)"
else
  rc=$?
  rm -f -- "$tmp_video"
  echo "volt-finish.sbatch: ffmpeg failed (exit $rc)" >&2
  exit "$rc"
fi
