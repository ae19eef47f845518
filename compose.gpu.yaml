# GPU and MolMo, on top of docker-compose.yml:
#   docker compose -f docker-compose.yml -f compose.gpu.yaml up
# The policy and keypoint servers run from the CUDA image with one NVIDIA GPU each (needs the
# NVIDIA Container Toolkit); the keypoint server answers with MolMo, whose weights it loads
# before serving (--preload) from ./models/${HOMER_MOLMO_DIR:-Molmo-7B-D-0924}: without them it
# exits naming that folder and never reports healthy. wbc and eval stay on the CPU image.

x-gpu-image: &gpu-image
  build:
    context: .
    dockerfile: services/docker/gpu.Dockerfile
    args:
      TORCH_VERSION: "${HOMER_GPU_TORCH_VERSION:-2.13.0}"
      TORCH_INDEX_URL: "${HOMER_GPU_TORCH_INDEX_URL:-https://pypi.org/simple}"
  image: homer-gpu:latest
  deploy:
    resources:
      reservations:
        devices:
          - driver: nvidia
            count: 1
            capabilities: [gpu]

services:
  keypoints:
    <<: *gpu-image
    command: ["homer", "keypoints", "serve", "--host", "0.0.0.0", "--port", "50052",
              "--backend", "molmo", "--preload", "--device", "cuda",
              "--model", "/models/${HOMER_MOLMO_DIR:-Molmo-7B-D-0924}"]
    volumes: ["./models:/models:ro"]
    healthcheck:
      # Loading a 7B model takes minutes; the server answers health checks only once it has.
      retries: 30
      start_period: 600s

  policy:
    <<: *gpu-image
    command: ["homer", "policy", "serve", "--host", "0.0.0.0", "--port", "50053", "--device", "cuda",
              "--keypose", "${HOMER_KEYPOSE_RUN:-/app/homer_policy/pretrained/cube_cond_cpu/keypose}",
              "--dense", "${HOMER_DENSE_RUN:-/app/homer_policy/pretrained/cube_cond_cpu/dense}"]
