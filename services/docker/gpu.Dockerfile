# GPU image: the policy server and the keypoint server with MolMo (bf16) for compose.gpu.yaml.
# Same Python base image as the CPU one. PyPI's Linux torch wheels carry their CUDA runtime
# (the nvidia-* wheels), so this image builds on a machine without a GPU; running it needs an
# NVIDIA driver on the host and the NVIDIA Container Toolkit.
FROM python:3.11-slim

# The CUDA build PyPI serves by default; e.g. TORCH_VERSION=2.13.0+cu126 with
# TORCH_INDEX_URL=https://download.pytorch.org/whl/cu126 for an older driver.
ARG TORCH_VERSION=2.13.0
ARG TORCH_INDEX_URL=https://pypi.org/simple

RUN apt-get update \
    && apt-get install -y --no-install-recommends libegl1 libgl1 libopengl0 \
    && rm -rf /var/lib/apt/lists/*

RUN useradd --uid 1000 --user-group --home-dir /home/homer --create-home --shell /usr/sbin/nologin homer \
    && chmod 1777 /home/homer
# MolMo's remote code is cached under HOME (HF_HOME); the weights come read-only from /models.
ENV HOME=/home/homer HF_HOME=/home/homer/.cache/huggingface HF_HUB_OFFLINE=1 PYTHONUNBUFFERED=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /app

RUN echo "torch==${TORCH_VERSION}" > /etc/homer-constraints.txt \
    && pip install --no-cache-dir --extra-index-url "${TORCH_INDEX_URL}" -c /etc/homer-constraints.txt "torch==${TORCH_VERSION}"

# Dependencies (runtime + policy + molmo extras; molmo pins a transformers release its remote
# code supports) and homer-client's (numpy, grpcio, protobuf) before the source, so that editing
# code does not reinstall them; homer-client itself is not on PyPI and comes from packages/ below.
COPY pyproject.toml ./
COPY packages/homer-client/pyproject.toml ./packages/homer-client/
RUN python -c "import tomllib; load = lambda f: tomllib.load(open(f, 'rb'))['project']; \
p = load('pyproject.toml'); c = load('packages/homer-client/pyproject.toml'); e = p['optional-dependencies']; \
print('\n'.join(d for d in c['dependencies'] + p['dependencies'] + e['policy'] + e['molmo'] if not d.startswith('homer-client')))" > /tmp/requirements.txt \
    && pip install --no-cache-dir -c /etc/homer-constraints.txt -r /tmp/requirements.txt \
    && rm /tmp/requirements.txt

COPY README.md ./
COPY packages ./packages
COPY homer ./homer
COPY homer_keypoints ./homer_keypoints
COPY homer_wbc ./homer_wbc
COPY homer_policy ./homer_policy
COPY homer_robot ./homer_robot
COPY services ./services
COPY clients ./clients
COPY protos ./protos
RUN pip install --no-cache-dir --no-deps ./packages/homer-client . \
    && python -c "import torch; assert torch.version.cuda, torch.__version__; print('torch', torch.__version__, 'CUDA', torch.version.cuda)"

USER homer
# Commands run outside /app: there the source folder homer/ would shadow the installed package
# (which maps clients/ and services/ to homer.clients and homer.services).
WORKDIR /home/homer
