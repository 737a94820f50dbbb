# The bher image: every process of the service (bher-replay, bher-learner, bher-actor,
# bher-router, bher run/train). Headless: MuJoCo simulates without any GL library; nothing
# here renders.
#
#   docker build -f deploy/Dockerfile -t bher .        (from the repository root)
#   docker compose -f deploy/docker-compose.yml build  (the same, as the compose file says:
#                                                       once, with the build arguments below)
FROM python:3.11-slim

ENV PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

WORKDIR /opt/bher

# torch first, as its own layer. The source is a build argument: by default the PyTorch CPU
# index (PyPI's build of the same version pulls several GB of CUDA libraries); a mirror of it
# with TORCH_INDEX_URL; or, with TORCH_FIND_LINKS (a wheel directory or URL, e.g. a machine's
# own wheel house), the +cpu build found there, its dependencies from the default index.
# constraints.txt pins torch==2.13.0, which 2.13.0+cpu meets.
#   docker build --build-arg TORCH_FIND_LINKS=http://127.0.0.1:8000/ --network host ...
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
ARG TORCH_FIND_LINKS=
COPY constraints.txt ./
RUN if [ -n "$TORCH_FIND_LINKS" ]; then \
        pip install -c constraints.txt --find-links "$TORCH_FIND_LINKS" "torch==2.13.0+cpu"; \
    else \
        pip install --index-url "$TORCH_INDEX_URL" "torch==2.13.0"; \
    fi

# the project's dependencies, pinned by constraints.txt, as their own layer (read from
# pyproject.toml), so that a change of the code alone does not reinstall them
COPY pyproject.toml ./
RUN python -c "import subprocess, sys, tomllib; \
deps = tomllib.load(open('pyproject.toml', 'rb'))['project']['dependencies']; \
subprocess.check_call([sys.executable, '-m', 'pip', 'install', '-c', 'constraints.txt', *deps])"

# the project itself
COPY README.md ./
COPY common ./common
COPY app ./app
COPY actor ./actor
COPY learner ./learner
COPY replay ./replay
RUN pip install --no-deps -c constraints.txt . \
    && pip check \
    && python -c "import bher.actor.main, bher.learner.main, bher.replay.main, \
bher.app.router, torch; print('bher image: torch', torch.__version__)"

# an unprivileged user; /runs is the run-directory volume (metrics, checkpoints, TensorBoard)
RUN useradd --create-home --uid 1000 bher && mkdir -p /runs && chown bher:bher /runs
USER bher
WORKDIR /runs

CMD ["bher", "--help"]
