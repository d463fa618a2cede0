#!/usr/bin/env bash
# Entrypoint of the a2pr image: runs its command, the same commands docs/deploy.md documents.
#
#   entrypoint.sh a2pr learner serve ...                    any command: exec'd as is
#   entrypoint.sh ray-head RAY_START_ARGS... -- COMMAND...  `ray start --head RAY_START_ARGS`,
#                                                           then exec COMMAND (the evaluator driver)
#
# ray-head is what the compose service of that name runs: the Ray head and, on the same node,
# the evaluator driver that follows the learner and fans checkpoints out to the workers' actors.
# When the driver exits the container ends, and Ray's processes with it (nothing here calls
# `ray stop`, which stops every Ray process of the user on the machine, not only these).
set -euo pipefail

if [[ $# -eq 0 ]]; then
    exec a2pr --help
fi

if [[ "$1" == "ray-head" ]]; then
    shift
    ray_args=()
    while [[ $# -gt 0 && "$1" != "--" ]]; do
        ray_args+=("$1")
        shift
    done
    if [[ $# -lt 2 ]]; then
        echo "entrypoint.sh ray-head: expected RAY_START_ARGS... -- COMMAND..., got no command after '--'" >&2
        exit 2
    fi
    shift  # the "--"
    ray start --head "${ray_args[@]}"
    exec "$@"
fi

exec "$@"
