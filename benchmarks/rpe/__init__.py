"""The relative pose benchmark behind ``python -m benchmarks.rpe_compare``: data set loaders (``datasets``), metrics
(``metrics``), matchers x solver paths (``methods``), the per-data-set runner (``runner``) and outputs (``report``)."""
