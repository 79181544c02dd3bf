# App image: Flower's official SuperExec image (flwr 1.42.0) plus this project and its
# dependencies, so the SuperExec can run the UMEDA ServerApp (beside the SuperLink) and
# ClientApp (beside each SuperNode) without installing anything at run time.
#
#   docker build -f docker/Dockerfile -t umeda-superexec:0.1.0 .        # from the repo root
#
# CPU torch: pass the PyTorch CPU wheel index of your platform (see PyTorch's install
# page) as TORCH_INDEX_URL; without it pip takes torch from the default index, which on
# x86_64 Linux is the multi-GB CUDA build. constraints.txt pins the torch version.
ARG FLWR_VERSION=1.42.0
FROM flwr/superexec:${FLWR_VERSION}

ARG TORCH_INDEX_URL=""

WORKDIR /app
COPY --chown=app:app pyproject.toml README.md constraints.txt ./
COPY --chown=app:app umeda_flwr/ umeda_flwr/
COPY --chown=app:app clients/ clients/
COPY --chown=app:app strategies/ strategies/
RUN python -m pip install --no-cache-dir -c constraints.txt \
        ${TORCH_INDEX_URL:+--extra-index-url "$TORCH_INDEX_URL"} . \
    && python -c "import flwr, torch, umeda_flwr; print('flwr', flwr.__version__, 'torch', torch.__version__)"

# The app's dependencies are baked in: never `uv sync` a fresh environment per run.
ENV FLWR_DISABLE_RUNTIME_DEPENDENCY_INSTALLATION=1
ENTRYPOINT ["flower-superexec"]
