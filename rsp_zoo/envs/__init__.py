"""Environments: the Gymnasium observation wrappers (``rsp_zoo.envs.gym``) and the headless
MetaWorld environment that the robot probe and the training-video recipes share
(``rsp_zoo.envs.metaworld``). Both need extras (``gym``, ``robot``), so nothing is imported here."""
