#!/usr/bin/env bash
# System packages Volt builds against, installed when missing (Debian, as root):
#   libnetcdf-dev, libhdf5-dev, pkg-config   NetCDF-3/4 input (the netcdf crate links libnetcdf)
# With --tests also what the tests use:
#   util-linux (mount: a small tmpfs is a real full disk), python3 netCDF4 + numpy (the
#   independent reader the NetCDF tests compare against) and h5py (writes plain HDF5 files)
# With --cluster also slurm-wlm and munge (the one-node cluster of the Slurm test).
set -euo pipefail
want=(libnetcdf-dev libhdf5-dev pkg-config)
tests=false
for a in "$@"; do
  case $a in
    --tests) tests=true; want+=(util-linux) ;;
    --cluster) want+=(slurm-wlm munge) ;;
    *) echo "setup.sh: unknown option $a" >&2; exit 2 ;;
  esac
done
missing=()
for p in "${want[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  if [ "$(id -u)" != 0 ]; then
    echo "setup.sh: please install: ${missing[*]} (e.g. sudo apt-get install ${missing[*]})" >&2
    exit 1
  fi
  echo "setup.sh: installing ${missing[*]}" >&2
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}" >/dev/null
fi
if $tests && ! python3 -c "import netCDF4, numpy, h5py" 2>/dev/null; then
  echo "setup.sh: installing python netCDF4, numpy and h5py" >&2
  python3 -m pip install -q --disable-pip-version-check --root-user-action=ignore netCDF4 numpy h5py
fi
