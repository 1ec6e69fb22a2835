from sb3_spaars.common.advantage_weights import awr_weights
from sb3_spaars.iql.iql import IQL, expectile_loss
from sb3_spaars.iql.policies import IQLPolicy

__all__ = ["IQL", "IQLPolicy", "awr_weights", "expectile_loss"]
