# policylib, CPU only. Two targets, both from the repository root:
#
#   docker build -f docker/Dockerfile --target robot -t policylib:robot .   # serving side: no torch
#   docker build -f docker/Dockerfile -t policylib:cpu .                    # everything (target full)
#
# `robot` is the robot install (`pip install .`): the policy server, the store commands, the
# supervisor and `policylib secure`; it holds none of torch, SB3, gymnasium, Meta-World or
# MuJoCo. `full` adds the training set (`pip install .[train]`): training, evaluation and the
# Meta-World robot controller example. Run either with `docker run --init` (compose sets
# `init: true`): the image has no init of its own. See docker/README.md and docker/compose.yaml.

# --------------------------------------------------------------------------- common base
FROM python:3.11-slim AS base

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    # small matrix-vector products: one BLAS thread is fastest and leaves the cores to the env
    OPENBLAS_NUM_THREADS=1 \
    OMP_NUM_THREADS=1 \
    MKL_NUM_THREADS=1 \
    # the default store of every policylib command in the container (a volume in compose)
    POLICYLIB_STORE=/data/store

# /data: the store; /runs: training runs; /pki: the deployment's PKI (certs-init);
# /certs: one role's certificates and Zenoh config, mounted read-only
RUN useradd --create-home --uid 1000 robot \
 && mkdir -p /data /runs /pki /certs \
 && chown robot:robot /data /runs /pki \
 && chmod 0700 /pki

# the build context holds only what .dockerignore lets through; the sources go to /src and
# are deleted after the install, so every check below imports the installed package
WORKDIR /src

# --------------------------------------------------------------------------- robot
FROM base AS robot

# dependencies first (a cached layer), then the code
COPY pyproject.toml README.md ./
RUN mkdir -p policylib adapters_store supervisor \
 && touch policylib/__init__.py adapters_store/__init__.py supervisor/__init__.py \
 && pip install . \
 && pip uninstall -y policylib \
 && rm -rf /src/*
COPY pyproject.toml README.md ./
COPY policylib ./policylib
COPY adapters_store ./adapters_store
COPY supervisor ./supervisor
RUN pip install --no-deps . \
 && cd / && rm -rf /src \
 && python -c "import importlib.util as u, sys, policylib, policylib.serve.server, policylib.serve.secure, policylib.trust, adapters_store, supervisor.cli; assert 'site-packages' in policylib.__file__, policylib.__file__; heavy = [m for m in ('torch', 'stable_baselines3', 'gymnasium', 'metaworld', 'mujoco') if m in sys.modules or u.find_spec(m)]; assert not heavy, f'the robot install holds {heavy}'" \
 && policylib --version && policylib-supervisor --help > /dev/null
COPY examples /app/examples

WORKDIR /app
USER robot
VOLUME ["/data"]
EXPOSE 7447 9464
ENTRYPOINT ["policylib"]
# TLS with mTLS and ACLs: mount a server config and its certificates at /certs (see
# docker/README.md, "Add a robot on another machine"); plain TCP beyond loopback needs `serve --insecure`
CMD ["serve", "--zenoh-config", "/certs/server.json5"]

# --------------------------------------------------------------------------- full
FROM base AS full

ENV MUJOCO_GL=egl

# libgl1/libegl1: MuJoCo's OpenGL loader (headless: nothing is rendered, the renderer imports)
RUN apt-get update \
 && apt-get install -y --no-install-recommends libgl1 libegl1 \
 && rm -rf /var/lib/apt/lists/*

# torch FIRST, from the CPU index: any later "torch==2.13.0" requirement is then already met
# (2.13.0+cpu satisfies ==2.13.0) and pip never pulls the multi-GB CUDA build.
RUN pip install torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu

COPY pyproject.toml README.md ./
RUN mkdir -p policylib adapters_store supervisor \
 && touch policylib/__init__.py adapters_store/__init__.py supervisor/__init__.py \
 && pip install ".[train]" \
 && pip uninstall -y policylib \
 && rm -rf /src/*
COPY pyproject.toml README.md ./
COPY policylib ./policylib
COPY adapters_store ./adapters_store
COPY supervisor ./supervisor
RUN pip install --no-deps . \
 && cd / && rm -rf /src \
 && python -c "import torch, zenoh, metaworld, policylib, policylib.serve.server, policylib.train.loop, supervisor.cli; assert 'site-packages' in policylib.__file__, policylib.__file__; assert torch.__version__.startswith('2.13.0'), torch.__version__" \
 && policylib --version
COPY examples /app/examples

WORKDIR /app
USER robot
VOLUME ["/data"]
EXPOSE 7447
ENTRYPOINT ["policylib"]
CMD ["serve", "--zenoh-config", "/certs/server.json5"]
