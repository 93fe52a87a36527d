# Table of contents: the intro page, then the chapters in reading order. Chapters are numbered
# across the parts, so the book's own figures read "Fig. 2.1" and never clash with the paper's
# "Fig. 5". The build executes the notebooks in the order of their file names: the reproduction
# report (14) and the closing chapter (15) read the findings that every chapter before them records.
format: jb-book
root: book/intro
parts:
  - caption: The paper reproduced
    numbered: true
    chapters:
      - file: book/01_gumowski_mira
      - file: book/02_region_estimation
      - file: book/03_naf_architecture
      - file: book/04_training
      - file: book/05_learned_controller
  - caption: Beyond the paper (ours)
    numbered: true
    chapters:
      - file: book/06_bias_removal
      - file: book/07_beyond_the_paper
      - file: book/08_more_maps
      - file: book/09_poincare_flow
      - file: book/10_periodic_orbits
      - file: book/11_robustness
      - file: book/12_deep_rl_baselines
      - file: book/13_dysts_catalogue
  - caption: What the book found
    numbered: true
    chapters:
      - file: book/14_reproduction_report
      - file: book/15_what_we_found
  - caption: Reference
    numbered: false
    chapters:
      - file: book/glossary
      - file: book/notation
