/* HardStopLink: sizes and value references (the same in FMI2.xml and FMI3.xml). */
#ifndef HARD_STOP_LINK_CONFIG_H
#define HARD_STOP_LINK_CONFIG_H

#define MODEL_NAME "HardStopLink"
#define INSTANTIATION_TOKEN "{9c4e1f70-2a6b-4d83-8e5f-3b7a1c0d6e92}"

enum {
    VR_TIME_ = 0,
    VR_U,
    VR_X1,
    VR_X2,
    VR_DER_X1,
    VR_DER_X2,
    VR_AT_STOP,
    VR_Z_STOP,
    VR_K,
    VR_T,
    VR_XI,
    VR_D,
    VR_SOLVER_STEP_,
    N_VARIABLES_
};

#define N_VARIABLES N_VARIABLES_
#define N_STATES 2
#define N_EVENT_INDICATORS 1
#define N_MODES 1
#define VR_TIME VR_TIME_
#define INPUT_RANGES {{VR_U, -100.0, 100.0}}
#define VR_SOLVER_STEP VR_SOLVER_STEP_

#endif
