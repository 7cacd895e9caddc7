# Built-in pool libero-suites. Task lists generated from the LIBERO
# catalogue (task ids, example instructions = Task.language) plus hand-written descriptions.
# Descriptions: simple = literal actions and objects; abstract = intent only, no object names.
# Experts are the paper's LIBERO LoRA specialists on pi0-base; no adapter weights ship here.
name: libero-suites
description: 'One specialist per main LIBERO suite: Spatial, Object, Goal and LIBERO-10 (long-horizon).'
backbone:
  kind: pi0-base
# Default: the cascade gated on novelty. MiniLM over the descriptions and the trained tasks'
# instructions, max similarity, plus 0.3 x the best description similarity and 1.0 x the template
# similarity (rare words masked), decides every instruction some example comes within cosine 0.9
# of (a trained task, in milliseconds). An instruction no example comes that close to (most likely
# a task no expert was shown) weighs the descriptions by 2 instead, and the bundled SmolLM2-135M
# channel router's posterior, raised to the power 8, multiplies MiniLM's (a product of experts:
# MiniLM's softmax at temperature 0.05 is peaked, and a larger power lets the LM overrule it more
# often; from λ 1 on it already overrules some). The threshold and the LM
# weight were chosen on the dev half (docs/results/routing-novelty-dev.json; the grid was widened
# from λ ≤ 5 to λ ≤ 20 after the test half of the λ = 2 default had been read), the weight 2 of
# novel descriptions in an earlier exploration on the same dev cells. Zero-shot: nothing is fitted to
# the texts. The linear probe (probe_c: 100, template_min_df: 5: logistic regression fitted at load
# on these texts) is an option (README routing table), not the default: a fitted classifier is not
# the zero-shot router MoIRA promises. Issue 22 (chosen on the dev halves of the catalogue and the
# blind set, docs/results/routing-robust.md): before MiniLM reads an instruction, fillers, greetings
# and polite frames are removed and every word outside the pool's vocabulary that is not English is
# corrected towards it (within 2 edits); the SmolLM2 stage reads the same text; and 2 x the expert's
# best word coverage (idf-weighted share of the instruction's words one of its texts holds) is added.
routing:
  router: cascade
  descriptions: simple
  options:
    mode: channel
    shortlist: 4
    gate_on: novelty
    lm_weight: 8.0
    embedding_descriptions: all
    embedding_options:
      description_weight: 0.3
      template_weight: 1.0
      novelty_threshold: 0.9
      novel_description_weight: 2.0
      normalize: true
      spelling: 2
      lexical_weight: 2.0
# Calibrated abstention (`moira calibrate`): abstain when the best expert's score is below score_threshold.
calibration:
- router: prompt/channel/simple+x6
  model: SmolLM2-135M-Instruct
  score_threshold: 1.4669
  alpha: 0.05
  n: 160
  sources:
  - 40 example instructions, each with its own task hidden
  - 60 libero rephrasings (dev half)
  - 60 of them again with their own task hidden
- router: embedding/all+d0.3+t1
  model: st:all-MiniLM-L6-v2
  score_threshold: 1.4846
  alpha: 0.05
  n: 160
  sources:
  - 40 example instructions, each with its own task hidden
  - 60 libero rephrasings (dev half)
  - 60 of them again with their own task hidden
- router: embedding/all+d0.3+t1+m5+p100
  model: st:all-MiniLM-L6-v2
  score_threshold: 1.529
  alpha: 0.05
  n: 160
  sources:
  - 40 example instructions, each with its own task hidden
  - 60 libero rephrasings (dev half)
  - 60 of them again with their own task hidden
- router: embedding/all+d0.3+t1+n0.9d2
  model: st:all-MiniLM-L6-v2
  score_threshold: 1.4846
  alpha: 0.05
  n: 160
  sources:
  - 40 example instructions, each with its own task hidden
  - 60 libero rephrasings (dev half)
  - 60 of them again with their own task hidden
- router: cascade/channel/simple/m4/novelty/l8
  model: st:all-MiniLM-L6-v2
  score_threshold: 1.7785
  alpha: 0.05
  n: 320
  sources:
  - 40 example instructions, each with its own task hidden
  - 60 libero rephrasings (dev half)
  - 60 of them again with their own task hidden
  - '160 routing-dev rows (dev half: 40 plain, 40 spoken, 40 noisy, 20 terse, 20 verbose)'
  - 'thresholds by group: pooled 2.1644 (n 160), plain 2.3248 (n 100), spoken 1.9991 (n 40), noisy 1.8608 (n 40), terse 2.0728
    (n 20), verbose 1.7786 (n 20)'
- router: embedding/all+f+s2+d0.3+t1+w2+n0.9d2
  model: st:all-MiniLM-L6-v2
  score_threshold: 1.7785
  alpha: 0.05
  n: 320
  sources:
  - 40 example instructions, each with its own task hidden
  - 60 libero rephrasings (dev half)
  - 60 of them again with their own task hidden
  - '160 routing-dev rows (dev half: 40 plain, 40 spoken, 40 noisy, 20 terse, 20 verbose)'
  - 'thresholds by group: pooled 2.1644 (n 160), plain 2.3248 (n 100), spoken 1.9991 (n 40), noisy 1.8608 (n 40), terse 2.0728
    (n 20), verbose 1.7786 (n 20)'
experts:
- id: libero_spatial
  name: LIBERO-Spatial specialist
  descriptions:
    simple: Picks up the black bowl from a given spot, such as next to the ramekin, on the cookie box or at table
      center, and places the black bowl on the plate; the black bowl always goes to the plate.
    abstract: 'Spatial reasoning: locates the one item described by its position relative to surrounding landmarks,
      lifts it from there and sets it down at the same fixed target every time.'
  tasks:
  - pick_up_the_black_bowl_between_the_plate_and_the_ramekin_and_place_it_on_the_plate
  - pick_up_the_black_bowl_from_table_center_and_place_it_on_the_plate
  - pick_up_the_black_bowl_in_the_top_drawer_of_the_wooden_cabinet_and_place_it_on_the_plate
  - pick_up_the_black_bowl_next_to_the_cookie_box_and_place_it_on_the_plate
  - pick_up_the_black_bowl_next_to_the_plate_and_place_it_on_the_plate
  - pick_up_the_black_bowl_next_to_the_ramekin_and_place_it_on_the_plate
  - pick_up_the_black_bowl_on_the_cookie_box_and_place_it_on_the_plate
  - pick_up_the_black_bowl_on_the_ramekin_and_place_it_on_the_plate
  - pick_up_the_black_bowl_on_the_stove_and_place_it_on_the_plate
  - pick_up_the_black_bowl_on_the_wooden_cabinet_and_place_it_on_the_plate
  examples:
  - instruction: pick up the black bowl between the plate and the ramekin and place it on the plate
    task: pick_up_the_black_bowl_between_the_plate_and_the_ramekin_and_place_it_on_the_plate
  - instruction: pick up the black bowl from table center and place it on the plate
    task: pick_up_the_black_bowl_from_table_center_and_place_it_on_the_plate
  - instruction: pick up the black bowl in the top drawer of the wooden cabinet and place it on the plate
    task: pick_up_the_black_bowl_in_the_top_drawer_of_the_wooden_cabinet_and_place_it_on_the_plate
  - instruction: pick up the black bowl next to the cookie box and place it on the plate
    task: pick_up_the_black_bowl_next_to_the_cookie_box_and_place_it_on_the_plate
  - instruction: pick up the black bowl next to the plate and place it on the plate
    task: pick_up_the_black_bowl_next_to_the_plate_and_place_it_on_the_plate
  - instruction: pick up the black bowl next to the ramekin and place it on the plate
    task: pick_up_the_black_bowl_next_to_the_ramekin_and_place_it_on_the_plate
  - instruction: pick up the black bowl on the cookie box and place it on the plate
    task: pick_up_the_black_bowl_on_the_cookie_box_and_place_it_on_the_plate
  - instruction: pick up the black bowl on the ramekin and place it on the plate
    task: pick_up_the_black_bowl_on_the_ramekin_and_place_it_on_the_plate
  - instruction: pick up the black bowl on the stove and place it on the plate
    task: pick_up_the_black_bowl_on_the_stove_and_place_it_on_the_plate
  - instruction: pick up the black bowl on the wooden cabinet and place it on the plate
    task: pick_up_the_black_bowl_on_the_wooden_cabinet_and_place_it_on_the_plate
  tags:
  - libero
  - libero_spatial
- id: libero_object
  name: LIBERO-Object specialist
  descriptions:
    simple: Picks up one grocery item (alphabet soup, bbq sauce, butter, chocolate pudding, cream cheese, ketchup,
      milk, orange juice, salad dressing or tomato sauce) and places it in the basket.
    abstract: Recognises which one of many different packaged products is requested and collects it into the same
      container; the destination never changes, only the identity of the item to fetch does.
  tasks:
  - pick_up_the_alphabet_soup_and_place_it_in_the_basket
  - pick_up_the_bbq_sauce_and_place_it_in_the_basket
  - pick_up_the_butter_and_place_it_in_the_basket
  - pick_up_the_chocolate_pudding_and_place_it_in_the_basket
  - pick_up_the_cream_cheese_and_place_it_in_the_basket
  - pick_up_the_ketchup_and_place_it_in_the_basket
  - pick_up_the_milk_and_place_it_in_the_basket
  - pick_up_the_orange_juice_and_place_it_in_the_basket
  - pick_up_the_salad_dressing_and_place_it_in_the_basket
  - pick_up_the_tomato_sauce_and_place_it_in_the_basket
  examples:
  - instruction: pick up the alphabet soup and place it in the basket
    task: pick_up_the_alphabet_soup_and_place_it_in_the_basket
  - instruction: pick up the bbq sauce and place it in the basket
    task: pick_up_the_bbq_sauce_and_place_it_in_the_basket
  - instruction: pick up the butter and place it in the basket
    task: pick_up_the_butter_and_place_it_in_the_basket
  - instruction: pick up the chocolate pudding and place it in the basket
    task: pick_up_the_chocolate_pudding_and_place_it_in_the_basket
  - instruction: pick up the cream cheese and place it in the basket
    task: pick_up_the_cream_cheese_and_place_it_in_the_basket
  - instruction: pick up the ketchup and place it in the basket
    task: pick_up_the_ketchup_and_place_it_in_the_basket
  - instruction: pick up the milk and place it in the basket
    task: pick_up_the_milk_and_place_it_in_the_basket
  - instruction: pick up the orange juice and place it in the basket
    task: pick_up_the_orange_juice_and_place_it_in_the_basket
  - instruction: pick up the salad dressing and place it in the basket
    task: pick_up_the_salad_dressing_and_place_it_in_the_basket
  - instruction: pick up the tomato sauce and place it in the basket
    task: pick_up_the_tomato_sauce_and_place_it_in_the_basket
  tags:
  - libero
  - libero_object
- id: libero_goal
  name: LIBERO-Goal specialist
  descriptions:
    simple: Opens the top or middle drawer of the cabinet and puts the bowl inside, puts the bowl on the plate,
      stove or cabinet, puts cream cheese in the bowl and the wine bottle on the rack or cabinet, turns on the stove.
    abstract: 'Reaches whichever of many different end states is requested inside one unchanging scene: operating
      appliances and furniture or arranging items at varied destinations; reasoning about the goal.'
  tasks:
  - open_the_middle_drawer_of_the_cabinet
  - open_the_top_drawer_and_put_the_bowl_inside
  - push_the_plate_to_the_front_of_the_stove
  - put_the_bowl_on_the_plate
  - put_the_bowl_on_the_stove
  - put_the_bowl_on_top_of_the_cabinet
  - put_the_cream_cheese_in_the_bowl
  - put_the_wine_bottle_on_the_rack
  - put_the_wine_bottle_on_top_of_the_cabinet
  - turn_on_the_stove
  examples:
  - instruction: open the middle drawer of the cabinet
    task: open_the_middle_drawer_of_the_cabinet
  - instruction: open the top drawer and put the bowl inside
    task: open_the_top_drawer_and_put_the_bowl_inside
  - instruction: push the plate to the front of the stove
    task: push_the_plate_to_the_front_of_the_stove
  - instruction: put the bowl on the plate
    task: put_the_bowl_on_the_plate
  - instruction: put the bowl on the stove
    task: put_the_bowl_on_the_stove
  - instruction: put the bowl on top of the cabinet
    task: put_the_bowl_on_top_of_the_cabinet
  - instruction: put the cream cheese in the bowl
    task: put_the_cream_cheese_in_the_bowl
  - instruction: put the wine bottle on the rack
    task: put_the_wine_bottle_on_the_rack
  - instruction: put the wine bottle on top of the cabinet
    task: put_the_wine_bottle_on_top_of_the_cabinet
  - instruction: turn on the stove
    task: turn_on_the_stove
  tags:
  - libero
  - libero_goal
- id: libero_10
  name: LIBERO-10 (long-horizon) specialist
  descriptions:
    simple: 'Long-horizon pairs of steps: put both items in the basket, put both moka pots on the stove, put the
      white mug and the yellow and white mug on plates, put the book in the back compartment of the caddy.'
    abstract: 'Carries out long-horizon chores made of two chained sub-goals in varied rooms: handling two items
      in turn, or storing something and then closing its compartment, planning the sequence.'
  tasks:
  - KITCHEN_SCENE3_turn_on_the_stove_and_put_the_moka_pot_on_it
  - KITCHEN_SCENE4_put_the_black_bowl_in_the_bottom_drawer_of_the_cabinet_and_close_it
  - KITCHEN_SCENE6_put_the_yellow_and_white_mug_in_the_microwave_and_close_it
  - KITCHEN_SCENE8_put_both_moka_pots_on_the_stove
  - LIVING_ROOM_SCENE1_put_both_the_alphabet_soup_and_the_cream_cheese_box_in_the_basket
  - LIVING_ROOM_SCENE2_put_both_the_alphabet_soup_and_the_tomato_sauce_in_the_basket
  - LIVING_ROOM_SCENE2_put_both_the_cream_cheese_box_and_the_butter_in_the_basket
  - LIVING_ROOM_SCENE5_put_the_white_mug_on_the_left_plate_and_put_the_yellow_and_white_mug_on_the_right_plate
  - LIVING_ROOM_SCENE6_put_the_white_mug_on_the_plate_and_put_the_chocolate_pudding_to_the_right_of_the_plate
  - STUDY_SCENE1_pick_up_the_book_and_place_it_in_the_back_compartment_of_the_caddy
  examples:
  - instruction: turn on the stove and put the moka pot on it
    task: KITCHEN_SCENE3_turn_on_the_stove_and_put_the_moka_pot_on_it
  - instruction: put the black bowl in the bottom drawer of the cabinet and close it
    task: KITCHEN_SCENE4_put_the_black_bowl_in_the_bottom_drawer_of_the_cabinet_and_close_it
  - instruction: put the yellow and white mug in the microwave and close it
    task: KITCHEN_SCENE6_put_the_yellow_and_white_mug_in_the_microwave_and_close_it
  - instruction: put both moka pots on the stove
    task: KITCHEN_SCENE8_put_both_moka_pots_on_the_stove
  - instruction: put both the alphabet soup and the cream cheese box in the basket
    task: LIVING_ROOM_SCENE1_put_both_the_alphabet_soup_and_the_cream_cheese_box_in_the_basket
  - instruction: put both the alphabet soup and the tomato sauce in the basket
    task: LIVING_ROOM_SCENE2_put_both_the_alphabet_soup_and_the_tomato_sauce_in_the_basket
  - instruction: put both the cream cheese box and the butter in the basket
    task: LIVING_ROOM_SCENE2_put_both_the_cream_cheese_box_and_the_butter_in_the_basket
  - instruction: put the white mug on the left plate and put the yellow and white mug on the right plate
    task: LIVING_ROOM_SCENE5_put_the_white_mug_on_the_left_plate_and_put_the_yellow_and_white_mug_on_the_right_plate
  - instruction: put the white mug on the plate and put the chocolate pudding to the right of the plate
    task: LIVING_ROOM_SCENE6_put_the_white_mug_on_the_plate_and_put_the_chocolate_pudding_to_the_right_of_the_plate
  - instruction: pick up the book and place it in the back compartment of the caddy
    task: STUDY_SCENE1_pick_up_the_book_and_place_it_in_the_back_compartment_of_the_caddy
  tags:
  - libero
  - libero_10
