/* SaturationLink: sizes and value references (the same in FMI2.xml and FMI3.xml). */
#ifndef SATURATION_LINK_CONFIG_H
#define SATURATION_LINK_CONFIG_H

#define MODEL_NAME "SaturationLink"
#define INSTANTIATION_TOKEN "{2d9b7c41-5e8a-4f36-b1c2-7a0e9d3f5b18}"

enum {
    VR_TIME_ = 0,
    VR_U,
    VR_X,
    VR_DER_X,
    VR_X_LIMITED,
    VR_Z_X,
    VR_K,
    VR_T,
    VR_D,
    VR_SOLVER_STEP_,
    N_VARIABLES_
};

#define N_VARIABLES N_VARIABLES_
#define N_STATES 1
#define N_EVENT_INDICATORS 1
#define N_MODES 1
#define VR_TIME VR_TIME_
#define INPUT_RANGES {{VR_U, -100.0, 100.0}}
#define VR_SOLVER_STEP VR_SOLVER_STEP_

#endif
