# Conda environment for ecmfate (the package itself is pip-installed from this checkout).
#   conda env create -f environment.yml && conda activate ecmfate
name: ecmfate
channels:
  - conda-forge
  - bioconda
dependencies:
  - python=3.11
  - numpy>=1.26
  - scipy>=1.11
  - numba>=0.59
  - pandas>=2.0
  - h5py>=3.9
  - matplotlib>=3.8
  - seaborn>=0.13
  - pyyaml>=6.0
  - snakemake>=8.0
  - pygments
  - imageio-ffmpeg
  - pytest
  - pytest-xdist>=3.8
  - pip
  - pip:
      - -e .
