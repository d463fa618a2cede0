# GPU override: the CUDA image for every a2pr service and one NVIDIA GPU for the learner
# (needs the NVIDIA container toolkit). Submit runs with `--set device=cuda`.
#
#   A2PR_TORCH_VARIANT=cuda docker compose -f docker-compose.yml -f deploy/docker-compose.gpu.yml up --build

services:
  learner:
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]
