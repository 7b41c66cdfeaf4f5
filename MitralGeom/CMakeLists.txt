#-----------------------------------------------------------------------------
set(MODULE_NAME MitralGeom)

#-----------------------------------------------------------------------------
set(MODULE_PYTHON_SCRIPTS
  ${MODULE_NAME}.py
  )

set(MODULE_PYTHON_RESOURCES
  Resources/Icons/${MODULE_NAME}.png
  Resources/Icons/${MODULE_NAME}SampleData.png
  Resources/UI/${MODULE_NAME}.ui
  Resources/requirements.txt
  Resources/Terminologies/${MODULE_NAME}.term.json
  )

#-----------------------------------------------------------------------------
slicerMacroBuildScriptedModule(
  NAME ${MODULE_NAME}
  SCRIPTS ${MODULE_PYTHON_SCRIPTS}
  RESOURCES ${MODULE_PYTHON_RESOURCES}
  WITH_GENERIC_TESTS
  )

#-----------------------------------------------------------------------------
# Sample data (the extension's Resources/SampleData, each folder with its licence) goes beside
# the library, as MitralGeomLib/Resources/SampleData, where MitralGeomLib.sample_data_path()
# finds it; the module registers it with the Sample Data module.
set(_sample_data_source ${CMAKE_CURRENT_SOURCE_DIR}/../Resources/SampleData)
file(COPY ${_sample_data_source}
  DESTINATION ${CMAKE_BINARY_DIR}/${Slicer_QTSCRIPTEDMODULES_LIB_DIR}/MitralGeomLib/Resources
  )
install(DIRECTORY ${_sample_data_source}
  DESTINATION ${Slicer_INSTALL_QTSCRIPTEDMODULES_LIB_DIR}/MitralGeomLib/Resources
  COMPONENT RuntimeLibraries
  )

#-----------------------------------------------------------------------------
if(BUILD_TESTING)
  # The MitralGeomTest unittest in the module script, run inside Slicer.
  slicer_add_python_unittest(SCRIPT ${MODULE_NAME}.py)
endif()
