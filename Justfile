# o2g-warp stage recipes. `just --list` shows them all.
# Every recipe takes the workspace folder as WS (default: ws-demo) and a preset.

set shell := ["bash", "-euo", "pipefail", "-c"]

ws := "ws-demo"
preset := "demo"
o2g := "o2g"

# list the recipes
default:
    @just --list

# procedural city -> workspace (images, cameras, ground truth)
synth WS=ws PRESET=preset *ARGS="":
    {{o2g}} synth --preset {{PRESET}} --out {{WS}} {{ARGS}}

# RPC or pinhole cameras of real images -> workspace (e.g. just cameras ws-jax IMAGES RPCDIR)
cameras WS IMAGES RPC *ARGS="":
    {{o2g}} cameras --images {{IMAGES}} --rpc {{RPC}} --out {{WS}} {{ARGS}}

# multi-view stereo -> mvs/points.ply
mvs WS=ws PRESET=preset *ARGS="":
    {{o2g}} mvs --workspace {{WS}} --preset {{PRESET}} {{ARGS}}

# Z-Monotonic SDF per tile -> geometry/mesh.ply + UV atlas
geometry WS=ws PRESET=preset *ARGS="":
    {{o2g}} geometry --workspace {{WS}} --preset {{PRESET}} {{ARGS}}

# texture painting + restorer refinement -> texture/
texture WS=ws PRESET=preset *ARGS="":
    {{o2g}} texture --workspace {{WS}} --preset {{PRESET}} {{ARGS}}

# USD / USDZ / GLB -> export/
export WS=ws PRESET=preset *ARGS="":
    {{o2g}} export --workspace {{WS}} --preset {{PRESET}} {{ARGS}}

# metrics and report -> eval/
eval WS=ws PRESET=preset *ARGS="":
    {{o2g}} eval --workspace {{WS}} --preset {{PRESET}} {{ARGS}}

# train the restorer and export it to ONNX
train-restorer OUT="restorer-run" PRESET=preset *ARGS="":
    {{o2g}} train-restorer --out {{OUT}} --preset {{PRESET}} {{ARGS}}

# the whole chain on the built-in synthetic demo scene
demo WS=ws *ARGS="":
    {{o2g}} run --out {{WS}} --preset demo {{ARGS}}

# the paper protocol on the synthetic benchmark (long: hours on two cores)
bench-paper WS="ws-paper" *ARGS="":
    python benchmarks/bench_paper.py --out {{WS}} {{ARGS}}

# cameras -> mvs -> geometry -> texture -> export -> eval on DFC2019 JAX_068
jax068 DATA="../shared/data/jax068" WS="ws-jax068" *ARGS="":
    {{o2g}} run --real {{DATA}} --out {{WS}} --preset demo {{ARGS}}

# the default test run (what CI runs)
test *ARGS="":
    python -m pytest -q {{ARGS}}

# slow checks and the Blender import checks
test-slow *ARGS="":
    python -m pytest -q -m "slow or dcc" {{ARGS}}

# every benchmark script (minutes to hours; results go to benchmarks/results/)
bench:
    for b in benchmarks/bench_*.py; do echo "== $b"; python "$b"; done

# ruff and the type checker (mypy over an installed copy, so that the o2g_warp.* mapping resolves)
lint:
    ruff check .
    rm -rf .typecheck && python -m pip install -q --no-deps --no-build-isolation --target .typecheck .
    cd .typecheck && python -m mypy -p o2g_warp --config-file ../pyproject.toml
