#!/usr/bin/env bash
# Packs the wheels that the physics and model stages of benchmarks/gpu_suite.sh need into two
# carries instead of four (run on the development machine, from the project root, after
# ../shared/device/stage-wheels.sh has filled .whl/ and .whl-p*/).
#
# The wheels are unpacked into one site tree, Warp's examples, tests and warp-clang.so are
# dropped (warp-clang only compiles CPU kernels; Warp loads it only if present), and the tree is
# compressed with xz (warp.so: 110 MiB as deflated in the wheel, 74 MiB as xz). Training's
# input pipeline and logging (grain, array_record, portpicker, tensorboardX) and websockets are
# in too: the `eval` stage's agent part writes a random-init run through train_lib (2026-12-15,
# session 13: it failed on the H100 for want of grain, then portpicker).
#
# Output: .whl-pL0/ (the first ~50 MB) and .whl-pL1/ (the rest, the pyopengl and glfw wheels,
# a sha256 and install-lean.sh); .gitignore's /.whl-p*/ covers both.
# On the GPU host, in two calls back to back:
#   run(command="mkdir -p /tmp/stash && cp .whl-pL0/* /tmp/stash/", carry=[".whl-pL0"])
#   run(command="bash .whl-pL1/install-lean.sh && export PYTHONPATH=/tmp/site && ...",
#       carry=[".whl-pL1", "cache/minilm"])
set -euo pipefail
keep="mujoco- mujoco_mjx- trimesh- shapely- mapbox_earcut- mink- qpsolvers- daqp- zarr- numcodecs-
  donfig- google_crc32c- ml_collections- grain- array_record- portpicker- tensorboardx- websockets-"
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
mkdir -p "$work/site"
for prefix in $keep; do
  wheel=$(ls .whl/"$prefix"[0-9]*.whl)
  unzip -q -o "$wheel" -d "$work/site"
done
warp_sum=$(ls .whl/warp_lang-*.sha256)
warp_wheel="$work/$(basename "$warp_sum" .sha256)"
cat $(ls .whl-p*/warp_lang-*.part* | sort -V) > "$warp_wheel"
(cd "$work" && sha256sum -c --quiet "$OLDPWD/$warp_sum")
unzip -q -o "$warp_wheel" -d "$work/site"
rm -rf "$work/site/warp/examples" "$work/site/warp/tests" "$work/site/warp/bin/warp-clang.so" \
  "$warp_wheel"
tar -C "$work/site" -cf - . | xz -9e -T2 > "$work/site.tar.xz"
rm -rf .whl-pL0 .whl-pL1 && mkdir .whl-pL0 .whl-pL1
split -b 51800000 -d -a 1 "$work/site.tar.xz" "$work/site.tar.xz.part"
mv "$work/site.tar.xz.part0" .whl-pL0/
# the last (short) part rides with part 0, so that .whl-pL1 + cache/minilm + the tree stay under
# a call's 64 MiB (session 16: 62 MiB of parts 1-2 and wheels + 2.9 MiB of tree did not fit)
last=$(ls "$work"/site.tar.xz.part[1-9] | sort -V | tail -1)
[ "$last" != "$work/site.tar.xz.part1" ] && mv "$last" .whl-pL0/
mv "$work"/site.tar.xz.part[1-9] .whl-pL1/
cp .whl/pyopengl-*.whl .whl/glfw-*.whl .whl-pL1/
(cd "$work" && sha256sum site.tar.xz) > .whl-pL1/site.tar.xz.sha256
cat > .whl-pL1/install-lean.sh <<'EOF'
# On the GPU host, from the project root: joins the parts in /tmp/stash (carried in .whl-pL0 by
# the call before: part 0 and the last) with the parts here, in part order, checks them and
# unpacks into /tmp/site.
set -e
parts=()
for i in 0 1 2 3 4 5 6 7 8 9; do
  for d in /tmp/stash .whl-pL1; do
    if [ -f "$d/site.tar.xz.part$i" ]; then parts+=("$d/site.tar.xz.part$i"); fi
  done
done
cat "${parts[@]}" > /tmp/site.tar.xz
(cd /tmp && sha256sum -c --quiet "$OLDPWD/.whl-pL1/site.tar.xz.sha256")
mkdir -p /tmp/site
python3 -c "import tarfile; tarfile.open('/tmp/site.tar.xz', 'r:xz').extractall('/tmp/site', filter='fully_trusted')"
python3 -m pip install -q --no-index --no-deps --no-compile --target /tmp/site .whl-pL1/*.whl
echo installed-lean
EOF
du -sh .whl-pL0 .whl-pL1
