# Built-in pool gr1-embodiments (the paper's GR1 setting). Task lists generated from
# src/moira/tasks/data/gr1_tasks.yaml plus hand-written descriptions.
# tasks = the paper's training task of each embodiment; held_out_tasks = the paper's held-out tasks
# (also listed in meta.paper_held_out) and every other GR1 task of that embodiment (no adapter was
# trained on them). examples = the training tasks' best-known instructions (see gr1_tasks.yaml for
# how each was obtained). Descriptions: simple = literal actions and objects; abstract = intent only.
name: gr1-embodiments
description: 'The paper''s GR1 setting: one LoRA specialist on GR00T-N1-2B per GR1 embodiment (arms only, arms and
  waist, full upper body).'
backbone:
  kind: gr00t-n1-2b
# Measured best (README routing table): MiniLM over the simple descriptions. Issue 22's candidate
# (spelling s2r5, 0.25 x word coverage, calibrated by style) is not adopted here: it abstained on 90%
# of the built-in out-of-scope test half, below issue 9's 95% (docs/results/routing-robust.md); calibrated
# by style, its lowest style group would let more through, so it keeps the pooled rule too.
routing:
  router: embedding
  descriptions: simple
  calibration_groups: pooled
# Calibrated abstention (`moira calibrate`): abstain when the best expert's score is below score_threshold.
calibration:
- router: embedding/simple
  model: st:all-MiniLM-L6-v2
  score_threshold: 0.3292
  alpha: 0.05
  n: 37
  sources:
  - 3 example instructions, each with its own task hidden
  - 30 gr1 rephrasings (dev half)
  - 4 of them again with their own task hidden
- router: prompt/channel/simple+x6
  model: SmolLM2-135M-Instruct
  score_threshold: 0.8405
  alpha: 0.05
  n: 37
  sources:
  - 3 example instructions, each with its own task hidden
  - 30 gr1 rephrasings (dev half)
  - 4 of them again with their own task hidden
experts:
- id: gr1_arms_only
  name: GR1 arms-only specialist
  descriptions:
    simple: 'Color sorting: picks up the can and places it in the bin that has the same color as the can, red bin
      for a red can, blue bin for a blue can.'
    abstract: 'Sorting by color with the arms alone: grasps an item, recognises its color and drops it into the
      receptacle of the matching color, without moving the torso.'
  tasks:
  - CanSort
  held_out_tasks: []
  examples:
  - instruction: pick up the can and place it in the bin of the same color
    task: CanSort
  embodiment: arms_only
  tags:
  - gr1
  - arms_only
  meta:
    paper_held_out: []
    dataset_prefix: gr1_arms_only
- id: gr1_arms_waist
  name: GR1 arms-and-waist specialist
  descriptions:
    simple: Picks an object from a cutting board, placemat, plate or tray and places it in a basket, bowl, pan,
      pot, box or shelf; or puts the can, cup, milk, potato, wine or bottled water into the drawer, microwave or
      cabinet and closes the drawer, microwave or cabinet.
    abstract: 'Pick up an item, place it somewhere else: transfers objects between surfaces and containers on a
      table, or puts an item away inside storage and closes the storage.'
  tasks:
  - PlacematToPlate
  held_out_tasks:
  - CuttingboardToTieredBasket
  - WineToCabinet
  - CuttingboardToBasket
  - CuttingboardToCardboardBox
  - CuttingboardToPan
  - CuttingboardToPot
  - PlacematToBasket
  - PlacematToBowl
  - PlacematToTieredShelf
  - PlateToBowl
  - PlateToCardboardBox
  - PlateToPan
  - PlateToPlate
  - TrayToCardboardBox
  - TrayToPlate
  - TrayToPot
  - TrayToTieredBasket
  - TrayToTieredShelf
  - PlaceBottleToCabinet
  - PlaceMilkToMicrowave
  - PotatoToMicrowave
  - CupToDrawer
  - CanToDrawer
  examples:
  - instruction: pick the object from the placemat and place it in the plate
    task: PlacematToPlate
  embodiment: arms_waist
  tags:
  - gr1
  - arms_waist
  meta:
    paper_held_out:
    - CuttingboardToTieredBasket
    - WineToCabinet
    dataset_prefix: gr1_arms_waist
- id: gr1_full_upper_body
  name: GR1 full-upper-body specialist
  descriptions:
    simple: 'Uses arms, waist and head for two-handed tasks: pours the ball out of a cup into a bowl and sets the
      bowl on the green pad, or loads the coffee pod into the coffee machine and shuts its lid.'
    abstract: 'Two-handed work with arms, waist and head: pouring one vessel''s contents into another and moving
      it, or brewing a drink by inserting a refill into the machine and closing it.'
  tasks:
  - Pouring
  held_out_tasks:
  - Coffee
  examples:
  - instruction: pour the ball from the cup into the bowl, then place the bowl on the green pad
    task: Pouring
  embodiment: full_upper_body
  tags:
  - gr1
  - full_upper_body
  meta:
    paper_held_out:
    - Coffee
    dataset_prefix: gr1_full_upper_body
