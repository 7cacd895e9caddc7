name: metaworld
description: 'Meta-World v3: four skill-family LoRA specialists and a joint generalist on one language-conditioned MLP backbone'
backbone:
  kind: metaworld-mlp
  path: backbone.safetensors
  sha256: 75df19b3fe8bfa7c707cc18acb2e0dc8f1247abc0b96127ee8b233b5eea6d3a1
  config:
    state_dim: 39
    action_dim: 4
    text_dim: 384
    text_proj: 64
    hidden: 256
    horizon: 4
fallback: mw_generalist
# Chosen on the dev half (README): MiniLM over descriptions and trained instructions, plus 1.0 x description and 1.0 x template similarity, template words used by >= 5 examples; an instruction no example comes within cosine 0.8 of weighs the description by 2. Issue 22 (docs/results/routing-robust.md): fillers and polite frames removed, spelling corrected towards the pool's vocabulary (real words at a boost of 10), 2 x the best word coverage added.
routing:
  router: embedding
  descriptions: all
  options:
    description_weight: 1.0
    template_weight: 1.0
    template_min_df: 5
    novelty_threshold: 0.8
    novel_description_weight: 2.0
    normalize: true
    spelling: 2
    spelling_real_words: 10.0
    lexical_weight: 2.0
confidence_threshold: 0.0
# Calibrated abstention (`moira calibrate`): abstain when the best expert's score is below score_threshold.
calibration:
- router: embedding/all+d1+t1+m5+n0.8d2
  model: st:all-MiniLM-L6-v2
  score_threshold: 1.6598
  alpha: 0.05
  n: 142
  sources:
  - 46 example instructions, each with its own task hidden
  - 50 metaworld rephrasings (dev half)
  - 46 of them again with their own task hidden
- router: prompt/channel/simple+x6
  model: SmolLM2-135M-Instruct
  score_threshold: 0.9105
  alpha: 0.05
  n: 142
  sources:
  - 46 example instructions, each with its own task hidden
  - 50 metaworld rephrasings (dev half)
  - 46 of them again with their own task hidden
- router: embedding/all+d1+t1+m5
  model: st:all-MiniLM-L6-v2
  score_threshold: 1.6598
  alpha: 0.05
  n: 142
  sources:
  - 46 example instructions, each with its own task hidden
  - 50 metaworld rephrasings (dev half)
  - 46 of them again with their own task hidden
- router: embedding/all+f+s2r10+d1+t1+w2+m5+n0.8d2
  model: st:all-MiniLM-L6-v2
  score_threshold: 1.9536
  alpha: 0.05
  n: 342
  sources:
  - 46 example instructions, each with its own task hidden
  - 50 metaworld rephrasings (dev half)
  - 46 of them again with their own task hidden
  - '200 routing-dev rows (dev half: 50 plain, 50 spoken, 50 noisy, 25 verbose, 25 terse)'
  - 'thresholds by group: pooled 2.1463 (n 142), plain 2.3338 (n 100), spoken 2.1757 (n 50), noisy 2.1769 (n 50), verbose
    1.9536 (n 25), terse 2.5098 (n 25)'
experts:
- id: mw_articulate
  name: Articulated open/close specialist
  descriptions:
    simple: opens and closes doors, drawers, windows, faucets and box lids, and turns a door's lock knob to lock or unlock
      it
    abstract: changes the state of hinged, sliding or rotating fixtures between open and closed by moving them along their
      joint
  examples:
  - instruction: open the door by pulling its handle
    task: door-open-v3
  - instruction: close the open door
    task: door-close-v3
  - instruction: pull the drawer open
    task: drawer-open-v3
  - instruction: push the drawer closed
    task: drawer-close-v3
  - instruction: slide the window open
    task: window-open-v3
  - instruction: turn the faucet handle to open the tap
    task: faucet-open-v3
  - instruction: turn the faucet handle to close the tap
    task: faucet-close-v3
  - instruction: pick up the lid and close the box with it
    task: box-close-v3
  - instruction: turn the lock knob to lock the door
    task: door-lock-v3
  - instruction: turn the lock knob to unlock the door
    task: door-unlock-v3
  tasks:
  - door-open-v3
  - door-close-v3
  - drawer-open-v3
  - drawer-close-v3
  - window-open-v3
  - faucet-open-v3
  - faucet-close-v3
  - box-close-v3
  - door-lock-v3
  - door-unlock-v3
  held_out_tasks:
  - window-close-v3
  adapter:
    path: adapters/mw_articulate
    format: peft
    sha256: 5729539b3a911a2118c525b9b5ad0735923f294e9f55c1d3efbaa62f2a626b57
  tags:
  - specialist
  - articulate
  meta:
    seed: 1
    steps: 2000
    final_loss: 0.017581
    episodes: 120
- id: mw_press
  name: Press/pull/turn specialist
  descriptions:
    simple: presses buttons from the front or from above, presses or pulls handles up and down, pulls a lever and turns a
      dial
    abstract: 'actuates controls by applying force in one direction: pushing in, pressing down, lifting up or rotating a control'
  examples:
  - instruction: press the button on the front of the box
    task: button-press-v3
  - instruction: press the button down from above
    task: button-press-topdown-v3
  - instruction: press the button down from above behind the wall
    task: button-press-topdown-wall-v3
  - instruction: press the button on the coffee machine
    task: coffee-button-v3
  - instruction: press the handle down
    task: handle-press-v3
  - instruction: press the handle down from the side
    task: handle-press-side-v3
  - instruction: pull the handle up
    task: handle-pull-v3
  - instruction: pull the handle up from the side
    task: handle-pull-side-v3
  - instruction: pull the lever up
    task: lever-pull-v3
  - instruction: turn the dial
    task: dial-turn-v3
  tasks:
  - button-press-v3
  - button-press-topdown-v3
  - button-press-topdown-wall-v3
  - coffee-button-v3
  - handle-press-v3
  - handle-press-side-v3
  - handle-pull-v3
  - handle-pull-side-v3
  - lever-pull-v3
  - dial-turn-v3
  held_out_tasks:
  - button-press-wall-v3
  adapter:
    path: adapters/mw_press
    format: peft
    sha256: 0eae36b216f8617047eb395158d4a6b87765601629a191550b947a55c7215875
  tags:
  - specialist
  - press
  meta:
    seed: 2
    steps: 2000
    final_loss: 0.020728
    episodes: 120
- id: mw_grasp
  name: Pick-and-place specialist
  descriptions:
    simple: picks up a puck, block, ball, nut, peg, hammer or stick and places, inserts, dunks or uses it at a target
    abstract: grasps an object or tool, lifts and carries it, and releases, fits or applies it at a goal location
  examples:
  - instruction: pick up the puck and place it at the goal
    task: pick-place-v3
  - instruction: pick the puck out of the hole
    task: pick-out-of-hole-v3
  - instruction: move the cube from one bin into the other bin
    task: bin-picking-v3
  - instruction: pick up the block and place it on the shelf
    task: shelf-place-v3
  - instruction: pick up the ball and dunk it into the basket
    task: basketball-v3
  - instruction: pick up the nut and fit it onto the peg
    task: assembly-v3
  - instruction: pick the nut up off the peg
    task: disassemble-v3
  - instruction: pick up the hammer and hammer the nail in
    task: hammer-v3
  - instruction: pick up the peg and insert it into the hole from the side
    task: peg-insert-side-v3
  - instruction: pull the peg out of the side hole
    task: peg-unplug-side-v3
  - instruction: pick up the stick and use it to pull the container
    task: stick-pull-v3
  - instruction: pick up the stick and use it to push the container
    task: stick-push-v3
  tasks:
  - pick-place-v3
  - pick-out-of-hole-v3
  - bin-picking-v3
  - shelf-place-v3
  - basketball-v3
  - assembly-v3
  - disassemble-v3
  - hammer-v3
  - peg-insert-side-v3
  - peg-unplug-side-v3
  - stick-pull-v3
  - stick-push-v3
  held_out_tasks:
  - pick-place-wall-v3
  adapter:
    path: adapters/mw_grasp
    format: peft
    sha256: 0a62286a645fdf2a868ee2c814367bd682956671f458fe81b2b1d9ecf536f090
  tags:
  - specialist
  - grasp
  meta:
    seed: 3
    steps: 2000
    final_loss: 0.028102
    episodes: 144
- id: mw_push
  name: Push/slide/reach specialist
  descriptions:
    simple: moves the gripper to a goal point, or pushes, slides, sweeps or kicks a puck, plate, mug, block or ball to a target
    abstract: relocates the end effector or drives an object across the table surface by contact without lifting it
  examples:
  - instruction: reach the goal position with the gripper
    task: reach-v3
  - instruction: reach the goal position behind the wall with the gripper
    task: reach-wall-v3
  - instruction: push the puck to the goal
    task: push-v3
  - instruction: push the puck backwards to the goal
    task: push-back-v3
  - instruction: slide the plate into the goal
    task: plate-slide-v3
  - instruction: slide the plate sideways into the goal
    task: plate-slide-side-v3
  - instruction: slide the plate back out of the goal
    task: plate-slide-back-v3
  - instruction: slide the plate sideways back out of the goal
    task: plate-slide-back-side-v3
  - instruction: push the mug under the coffee machine
    task: coffee-push-v3
  - instruction: pull the mug out from the coffee machine
    task: coffee-pull-v3
  - instruction: kick the ball into the goal
    task: soccer-v3
  - instruction: sweep the puck off the table edge
    task: sweep-v3
  - instruction: sweep the puck into the hole
    task: sweep-into-v3
  - instruction: push the block into the hole with the gripper
    task: hand-insert-v3
  tasks:
  - reach-v3
  - reach-wall-v3
  - push-v3
  - push-back-v3
  - plate-slide-v3
  - plate-slide-side-v3
  - plate-slide-back-v3
  - plate-slide-back-side-v3
  - coffee-push-v3
  - coffee-pull-v3
  - soccer-v3
  - sweep-v3
  - sweep-into-v3
  - hand-insert-v3
  held_out_tasks:
  - push-wall-v3
  adapter:
    path: adapters/mw_push
    format: peft
    sha256: 716453ddf0907d111a74c3d99f75506c37d08c0d6a38cd9ca58cfba793e9ee92
  tags:
  - specialist
  - push
  meta:
    seed: 4
    steps: 2000
    final_loss: 0.014446
    episodes: 168
- id: mw_generalist
  name: Joint generalist
  descriptions:
    simple: 'does any Meta-World tabletop task: opening, pressing, pulling, picking, placing, pushing, sliding and reaching'
    abstract: a single policy tuned on every skill at once, used when no specialist clearly fits the instruction
  tasks: []
  held_out_tasks: []
  adapter:
    path: adapters/mw_generalist
    format: peft
    sha256: 9ed7f23c3ed47804cd89a25d3e123d8e5fe8df6af9f9befb76eac5eb2f681daf
  tags:
  - generalist
  meta:
    seed: 100
    steps: 2000
    final_loss: 0.044301
    trained_tasks:
    - door-open-v3
    - door-close-v3
    - drawer-open-v3
    - drawer-close-v3
    - window-open-v3
    - faucet-open-v3
    - faucet-close-v3
    - box-close-v3
    - door-lock-v3
    - door-unlock-v3
    - button-press-v3
    - button-press-topdown-v3
    - button-press-topdown-wall-v3
    - coffee-button-v3
    - handle-press-v3
    - handle-press-side-v3
    - handle-pull-v3
    - handle-pull-side-v3
    - lever-pull-v3
    - dial-turn-v3
    - pick-place-v3
    - pick-out-of-hole-v3
    - bin-picking-v3
    - shelf-place-v3
    - basketball-v3
    - assembly-v3
    - disassemble-v3
    - hammer-v3
    - peg-insert-side-v3
    - peg-unplug-side-v3
    - stick-pull-v3
    - stick-push-v3
    - reach-v3
    - reach-wall-v3
    - push-v3
    - push-back-v3
    - plate-slide-v3
    - plate-slide-side-v3
    - plate-slide-back-v3
    - plate-slide-back-side-v3
    - coffee-push-v3
    - coffee-pull-v3
    - soccer-v3
    - sweep-v3
    - sweep-into-v3
    - hand-insert-v3
    episodes: 552
meta:
  train_config:
    dataset: runs/data/metaworld-s0
    out: src/moira/experts/pools/metaworld
    seed: 0
    backbone_demos_per_task: 1
    backbone_steps: 800
    backbone_lr: 0.001
    backbone_sees_held_out: false
    adapter_steps: 2000
    adapter_lr: 0.003
    adapter_demos_per_task: null
    lora_rank: 16
    lora_alpha: 32
    batch_size: 256
    text_noise: 0.04
    model:
      state_dim: 39
      action_dim: 4
      text_dim: 384
      text_proj: 64
      hidden: 256
      horizon: 4
  backbone_loss: 0.074839
  backbone_tasks:
  - door-open-v3
  - door-close-v3
  - drawer-open-v3
  - drawer-close-v3
  - window-open-v3
  - faucet-open-v3
  - faucet-close-v3
  - box-close-v3
  - door-lock-v3
  - door-unlock-v3
  - button-press-v3
  - button-press-topdown-v3
  - button-press-topdown-wall-v3
  - coffee-button-v3
  - handle-press-v3
  - handle-press-side-v3
  - handle-pull-v3
  - handle-pull-side-v3
  - lever-pull-v3
  - dial-turn-v3
  - pick-place-v3
  - pick-out-of-hole-v3
  - bin-picking-v3
  - shelf-place-v3
  - basketball-v3
  - assembly-v3
  - disassemble-v3
  - hammer-v3
  - peg-insert-side-v3
  - peg-unplug-side-v3
  - stick-pull-v3
  - stick-push-v3
  - reach-v3
  - reach-wall-v3
  - push-v3
  - push-back-v3
  - plate-slide-v3
  - plate-slide-side-v3
  - plate-slide-back-v3
  - plate-slide-back-side-v3
  - coffee-push-v3
  - coffee-pull-v3
  - soccer-v3
  - sweep-v3
  - sweep-into-v3
  - hand-insert-v3
  missing_tasks: []
  rebuild: moira train metaworld --dataset runs/data/metaworld-s0 --record-episodes 12 --out src/moira/experts/pools/metaworld
    --seed 0 (records the demonstrations with `moira data record metaworld --seed 0` first when the dataset folder does not
    exist)
  dataset_info:
    source: metaworld scripted policies
    seed: 0
    noise: 0.1
    episodes_per_task: 12
    max_steps: 300
