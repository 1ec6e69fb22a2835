from sb3_spaars.rlpd.policies import RLPDPolicy
from sb3_spaars.rlpd.rlpd import RLPD

__all__ = ["RLPD", "RLPDPolicy"]
