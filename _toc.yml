# Table of contents: the intro page, then the chapters in reading order. Chapters are numbered,
# so the book's own figures read "Fig. 2.1" and never clash with the paper's "Fig. 5".
# Chapters 1-6 reproduce the paper; chapters 7-13 are ours (baselines, more systems, the Rossler
# return map, periodic orbits, robustness, deep-RL agents from Stable-Baselines3, the dysts catalogue).
format: jb-book
root: book/intro
options:
  numbered: true
chapters:
  - file: book/01_gumowski_mira
  - file: book/02_region_estimation
  - file: book/03_naf_architecture
  - file: book/04_training
  - file: book/05_learned_controller
  - file: book/06_reproduction_report
  - file: book/07_beyond_the_paper
  - file: book/08_more_maps
  - file: book/09_poincare_flow
  - file: book/10_periodic_orbits
  - file: book/11_robustness
  - file: book/12_deep_rl_baselines
  - file: book/13_dysts_catalogue
