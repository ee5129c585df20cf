"""The registered arm names alone, for command lines that must not load MuJoCo or Pinocchio to
offer ``--arm`` (:data:`shared.robot.arms.ARM_NAMES` is the registry's own; a test keeps them equal)."""

__all__ = ["ARM_NAMES", "DEFAULT_ARM"]

#: The names of :data:`shared.robot.arms.ARMS`, in its order.
ARM_NAMES: tuple[str, ...] = ("pa10", "panda", "xarm7", "ur5", "jaco", "so101")
#: The arm everything defaults to: the paper's.
DEFAULT_ARM = "pa10"
