# GPU override: one NVIDIA GPU for the learner (needs the NVIDIA container toolkit). The two
# variables pick the CUDA image for every a2pr service and make the learner train on the GPU:
#
#   A2PR_TORCH_VARIANT=cuda A2PR_LEARNER_DEVICE=cuda \
#     docker compose -f docker-compose.yml -f deploy/docker-compose.gpu.yml up --build

services:
  learner:
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]
