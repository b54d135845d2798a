# For forks: the same tests as .ci/run (the README's `make test`), on Python 3.11, CPU only.
name: tests
on:
  push:
  pull_request:
jobs:
  test:
    runs-on: ubuntu-latest
    timeout-minutes: 90
    steps:
      - uses: actions/checkout@v4
      - uses: actions/setup-python@v5
        with:
          python-version: "3.11"
      - name: Tests (make test builds .venv with the pinned CPU torch)
        env:
          # PyTorch's CPU wheels; without them torch==2.13.0 resolves to the multi-GB CUDA build on Linux.
          PIP_EXTRA_INDEX_URL: https://download.pytorch.org/whl/cpu
        run: bash .ci/run
