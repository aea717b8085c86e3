"""Robot-manipulation video to pre-train on, rendered from MetaWorld (the ``robot`` extra).

``metaworld`` renders the scripted experts' episodes of every task the MetaWorld probe does not
evaluate (``python -m training.robot_video.metaworld OUT_DIR``), ``randomise`` draws each episode's
random camera views and appearance. ``training/recipes/vit_t16_metaworld.sh`` runs them for the
embedded default model.
"""
