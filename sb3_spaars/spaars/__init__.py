from sb3_spaars.spaars.crossq import SPAARSCrossQ
from sb3_spaars.spaars.policies import EnsembleCritic, LatentActor, SPAARSPolicy
from sb3_spaars.spaars.spaars import SPAARS
from sb3_spaars.spaars.tqc import SPAARSTQC

MlpPolicy = SPAARSPolicy

__all__ = ["SPAARS", "SPAARSTQC", "EnsembleCritic", "LatentActor", "MlpPolicy", "SPAARSCrossQ", "SPAARSPolicy"]
