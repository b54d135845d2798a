import os

# Headless plotting everywhere in the tests; torch on one thread so two pytest workers share 2 cores well.
os.environ.setdefault("MPLBACKEND", "Agg")
os.environ.setdefault("OMP_NUM_THREADS", "1")
