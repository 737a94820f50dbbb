# The bher image: every process of the service (bher-replay, bher-learner, bher-actor,
# bher-router, bher run/train). Headless: MuJoCo simulates without any GL library; nothing
# here renders.
#
#   docker build -f deploy/Dockerfile -t bher .        (from the repository root)
#   docker compose -f deploy/docker-compose.yml build  (the same, as the compose file says)
FROM python:3.11-slim

ENV PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

WORKDIR /opt/bher

# torch first, as its own layer, from the PyTorch CPU index: PyPI's build of the same version
# pulls several GB of CUDA libraries. constraints.txt pins torch==2.13.0, which 2.13.0+cpu meets.
COPY constraints.txt ./
RUN pip install --index-url https://download.pytorch.org/whl/cpu "torch==2.13.0"

# the project, with every other version pinned by constraints.txt
COPY pyproject.toml README.md ./
COPY common ./common
COPY actor ./actor
COPY learner ./learner
COPY replay ./replay
RUN pip install -c constraints.txt . \
    && python -c "import bher.actor.main, bher.learner.main, bher.replay.main, torch; \
print('bher image: torch', torch.__version__)"

# an unprivileged user; /runs is the run-directory volume (metrics, checkpoints, TensorBoard)
RUN useradd --create-home --uid 1000 bher && mkdir -p /runs && chown bher:bher /runs
USER bher
WORKDIR /runs

CMD ["bher", "--help"]
