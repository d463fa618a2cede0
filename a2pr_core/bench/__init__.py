"""The benchmarks behind ``a2pr bench`` that need nothing but the science: the learner's update
rates, FLOPs and memory, dataset generation and denormals (``learner``), and the zoo's candidate
SAC trainers side by side (``zoo_trainers``). Figures only; nothing here is asserted. The
benchmarks that need the services (evaluation over Ray, the learner under load, soaks) are the
``services/cli/bench_*.py`` commands; one-off probes are the scripts in ``benchmarks/``."""
