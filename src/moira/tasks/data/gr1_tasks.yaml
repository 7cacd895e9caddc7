# GR1 tasks of the GR00T N1 simulation data (nvidia/PhysicalAI-Robotics-GR00T-X-Embodiment-Sim).
# A task id is the dataset folder's name after the last '.' (gr1_arms_waist.CanToDrawer -> CanToDrawer).
#
# split: MoIRA's split (train / held_out); "other" = a GR1 task the paper does not use, placed by
# embodiment. The 24 gr1_arms_waist names come from public GR00T fine-tuning scripts listing the
# dataset folders; CanSort, Pouring and Coffee from the dataset card's table.
#
# instruction: the best-known instruction. None of these was read from a dataset's
# meta/tasks.jsonl (no copy was readable offline), so every instruction_source says how it was
# obtained. Templates of robocasa/robocasa-gr1-tabletop-tasks:
#   "pick the {obj} from the {source} and place it in the {target}"   ({obj} is sampled per episode;
#                                                                     here it is left as "object")
#   "pick up the {obj}, place it into the {cabinet|drawer|microwave} and close the {...}"
# perturbed: hand-written meaning-preserving rephrasings (test data: not tuned to any description).

_templates:
  pnp: &pnp "template 'pick the {obj} from the {source} and place it in the {target}' of robocasa-gr1-tabletop-tasks, {obj} left generic (unconfirmed against the dataset, whose rows name a concrete object)"
  close_seen: &close_seen "template 'pick up the {obj}, place it into the {container} and close the {container}' of robocasa-gr1-tabletop-tasks; this exact string appears in public prompts built from GR00T GR1 data (unconfirmed against this dataset's meta/tasks.jsonl)"
  close: &close "template 'pick up the {obj}, place it into the {container} and close the {container}' of robocasa-gr1-tabletop-tasks, object guessed from the task name (unconfirmed against the dataset)"
  dexmg: &dexmg "hand-written from the DexMimicGen task definition (success check of the environment); no public instruction string found"

tasks:
  # ---- gr1_arms_only ---------------------------------------------------------------------------
  - id: CanSort
    embodiment: arms_only
    split: train
    instruction: pick up the can and place it in the bin of the same color
    instruction_source: *dexmg
    perturbed:
      - grab the can and put it into the bin that matches its color
      - sort the can by dropping it in the bin whose color is the same as the can
      - take the can and set it inside the same-colored bin

  # ---- gr1_full_upper_body ---------------------------------------------------------------------
  - id: Pouring
    embodiment: full_upper_body
    split: train
    instruction: pour the ball from the cup into the bowl, then place the bowl on the green pad
    instruction_source: *dexmg
    perturbed:
      - tip the cup so the ball falls into the bowl, and afterwards set the bowl on the green pad
      - empty the ball out of the cup into the bowl and then move the bowl onto the green pad
      - pour the cup's ball into the bowl and put the bowl down on the green pad
  - id: Coffee
    embodiment: full_upper_body
    split: held_out
    instruction: pick up the coffee pod, insert it into the coffee machine and close the lid
    instruction_source: *dexmg
    perturbed:
      - grab the coffee pod, put it into the coffee machine, then shut the lid
      - load the coffee pod into the coffee machine and close the machine's lid
      - take the coffee pod, place it in the coffee machine's holder and close the lid over it

  # ---- gr1_arms_waist: pick and place between tabletop containers ------------------------------
  - id: PlacematToPlate
    embodiment: arms_waist
    split: train
    instruction: pick the object from the placemat and place it in the plate
    instruction_source: *pnp
    perturbed:
      - take the object off the placemat and put it on the plate
      - grab the item lying on the placemat and set it onto the plate
      - move the object from the placemat over to the plate
  - id: CuttingboardToTieredBasket
    embodiment: arms_waist
    split: held_out
    instruction: pick the object from the cutting board and place it in the tiered basket
    instruction_source: *pnp
    perturbed:
      - take the object off the cutting board and put it into the tiered basket
      - grab the item on the cutting board and drop it in the tiered basket
      - move the object from the cutting board to the tiered basket
  - id: CuttingboardToBasket
    embodiment: arms_waist
    split: other
    instruction: pick the object from the cutting board and place it in the basket
    instruction_source: *pnp
    perturbed:
      - take the object off the cutting board and put it into the basket
      - grab the item on the cutting board and drop it in the basket
  - id: CuttingboardToCardboardBox
    embodiment: arms_waist
    split: other
    instruction: pick the object from the cutting board and place it in the cardboard box
    instruction_source: *pnp
    perturbed:
      - take the object off the cutting board and put it into the cardboard box
      - move the item on the cutting board into the cardboard box
  - id: CuttingboardToPan
    embodiment: arms_waist
    split: other
    instruction: pick the object from the cutting board and place it in the pan
    instruction_source: *pnp
    perturbed:
      - take the object off the cutting board and put it in the pan
      - grab the item on the cutting board and set it into the pan
  - id: CuttingboardToPot
    embodiment: arms_waist
    split: other
    instruction: pick the object from the cutting board and place it in the pot
    instruction_source: *pnp
    perturbed:
      - take the object off the cutting board and drop it into the pot
      - move the item lying on the cutting board into the pot
  - id: PlacematToBasket
    embodiment: arms_waist
    split: other
    instruction: pick the object from the placemat and place it in the basket
    instruction_source: *pnp
    perturbed:
      - take the object off the placemat and put it into the basket
      - grab the item on the placemat and drop it in the basket
  - id: PlacematToBowl
    embodiment: arms_waist
    split: other
    instruction: pick the object from the placemat and place it in the bowl
    instruction_source: *pnp
    perturbed:
      - take the object off the placemat and put it into the bowl
      - move the item lying on the placemat into the bowl
  - id: PlacematToTieredShelf
    embodiment: arms_waist
    split: other
    instruction: pick the object from the placemat and place it in the tiered shelf
    instruction_source: *pnp
    perturbed:
      - take the object off the placemat and put it on the tiered shelf
      - grab the item on the placemat and set it onto the tiered shelf
  - id: PlateToBowl
    embodiment: arms_waist
    split: other
    instruction: pick the object from the plate and place it in the bowl
    instruction_source: *pnp
    perturbed:
      - take the object off the plate and put it into the bowl
      - move the item on the plate over into the bowl
  - id: PlateToCardboardBox
    embodiment: arms_waist
    split: other
    instruction: pick the object from the plate and place it in the cardboard box
    instruction_source: *pnp
    perturbed:
      - take the object off the plate and put it into the cardboard box
      - grab the item on the plate and drop it in the cardboard box
  - id: PlateToPan
    embodiment: arms_waist
    split: other
    instruction: pick the object from the plate and place it in the pan
    instruction_source: *pnp
    perturbed:
      - take the object off the plate and put it in the pan
      - move the item on the plate into the pan
  - id: PlateToPlate
    embodiment: arms_waist
    split: other
    instruction: pick the object from the plate and place it in the other plate
    instruction_source: "template of robocasa-gr1-tabletop-tasks, {obj} left generic and the target worded 'the other plate' by us since source and target are both plates (unconfirmed against the dataset)"
    perturbed:
      - take the object off one plate and put it on the other plate
      - move the item from the plate over to the second plate
  - id: TrayToCardboardBox
    embodiment: arms_waist
    split: other
    instruction: pick the object from the tray and place it in the cardboard box
    instruction_source: *pnp
    perturbed:
      - take the object off the tray and put it into the cardboard box
      - grab the item on the tray and drop it in the cardboard box
  - id: TrayToPlate
    embodiment: arms_waist
    split: other
    instruction: pick the object from the tray and place it in the plate
    instruction_source: *pnp
    perturbed:
      - take the object off the tray and put it on the plate
      - move the item lying on the tray onto the plate
  - id: TrayToPot
    embodiment: arms_waist
    split: other
    instruction: pick the object from the tray and place it in the pot
    instruction_source: *pnp
    perturbed:
      - take the object off the tray and drop it into the pot
      - grab the item on the tray and put it in the pot
  - id: TrayToTieredBasket
    embodiment: arms_waist
    split: other
    instruction: pick the object from the tray and place it in the tiered basket
    instruction_source: *pnp
    perturbed:
      - take the object off the tray and put it into the tiered basket
      - move the item on the tray into the tiered basket
  - id: TrayToTieredShelf
    embodiment: arms_waist
    split: other
    instruction: pick the object from the tray and place it in the tiered shelf
    instruction_source: *pnp
    perturbed:
      - take the object off the tray and put it on the tiered shelf
      - grab the item on the tray and set it onto the tiered shelf

  # ---- gr1_arms_waist: put an object away and close the door or drawer -------------------------
  - id: WineToCabinet
    embodiment: arms_waist
    split: held_out
    instruction: pick up the wine, place it into the cabinet and close the cabinet
    instruction_source: *close_seen
    perturbed:
      - grab the wine, put it inside the cabinet and shut the cabinet
      - put the wine in the cabinet and then close the cabinet door
      - take the wine, store it in the cabinet, and close the cabinet afterwards
  - id: PlaceBottleToCabinet
    embodiment: arms_waist
    split: other
    instruction: pick up the bottled water, place it into the cabinet and close the cabinet
    instruction_source: *close_seen
    perturbed:
      - grab the bottled water, put it inside the cabinet and shut the cabinet
      - put the bottle of water in the cabinet and then close the cabinet door
  - id: PlaceMilkToMicrowave
    embodiment: arms_waist
    split: other
    instruction: pick up the milk, place it into the microwave and close the microwave
    instruction_source: *close_seen
    perturbed:
      - grab the milk, put it inside the microwave and shut the microwave
      - put the milk in the microwave and then close the microwave door
  - id: PotatoToMicrowave
    embodiment: arms_waist
    split: other
    instruction: pick up the potato, place it into the microwave and close the microwave
    instruction_source: *close_seen
    perturbed:
      - grab the potato, put it inside the microwave and shut the microwave
      - put the potato in the microwave and then close the microwave door
  - id: CupToDrawer
    embodiment: arms_waist
    split: other
    instruction: pick up the cup, place it into the drawer and close the drawer
    instruction_source: *close
    perturbed:
      - grab the cup, put it inside the drawer and push the drawer shut
      - put the cup in the drawer and then close the drawer
  - id: CanToDrawer
    embodiment: arms_waist
    split: other
    instruction: pick up the can, place it into the drawer and close the drawer
    instruction_source: *close
    perturbed:
      - grab the can, put it inside the drawer and push the drawer shut
      - put the can in the drawer and then close the drawer
