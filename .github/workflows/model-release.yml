# Example: gate a grasp-model release with graspaudit (docs/ci-gate.md).
#
# Copy this file into the repository that holds your model, put a graspaudit.toml beside
# it, and change MODEL. The gate's exit code decides the job: 0 lets the release through,
# 1 (FAIL), 3 (bad input), 4 (the model file would run code) and 5 (the audit could not
# run to a verdict) fail it. The reports are uploaded whatever the outcome.
name: model release gate

on:
  push:
    tags: ["model-v*"]
  workflow_dispatch:
    inputs:
      model:
        description: "Model file to gate"
        default: "path/to/model.pt"

permissions:
  contents: read
  security-events: write  # github/codeql-action/upload-sarif

jobs:
  gate:
    runs-on: ubuntu-latest
    env:
      MODEL: ${{ inputs.model || 'path/to/model.pt' }}
    steps:
      - uses: actions/checkout@v5
        with:
          lfs: true  # model files usually live in Git LFS

      - uses: actions/setup-python@v6
        with:
          python-version: "3.11"

      - name: Install graspaudit
        run: |
          python -m pip install --upgrade pip
          # the CPU build of torch: no CUDA download, and the version graspaudit is tested with
          pip install torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu
          # or a pinned release, or "git+https://github.com/OWNER/graspaudit@TAG"
          pip install graspaudit

      - name: Gate the model
        run: >-
          graspaudit gate "$MODEL" --policy graspaudit.toml
          --format junit --output gate.junit.xml
          --format sarif --output gate.sarif
          --format html --output gate.html

      - name: Upload SARIF to code scanning
        if: always() && hashFiles('gate.sarif') != ''
        uses: github/codeql-action/upload-sarif@v4
        with:
          sarif_file: gate.sarif
          category: graspaudit-gate

      - name: Upload the HTML and JUnit reports
        if: always()
        uses: actions/upload-artifact@v4
        with:
          name: graspaudit-gate-reports
          path: |
            gate.html
            gate.junit.xml
            gate.sarif
          if-no-files-found: warn
